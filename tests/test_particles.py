"""Particle update (MODEL.md section 2): count, resets on the integer counter, slots."""

import jax
import numpy as np
import pytest

from jsmoke import _particles as P
from jsmoke import _setup as S
from jsmoke._scene import RenderSettings, SmokeSettings

SMOKE = SmokeSettings(grid=(2, 3), spacing=0.5, center=(1.0, 0.2, -1.0), per_slot=5,
                      lifetime=0.5, rise_speed=0.7, buoyancy=0.3, drag=0.4, jitter=0.2,
                      spawn_jitter=0.1)
DT = 0.05


def run(steps):
    c = P.make_consts(SMOKE, DT)
    noise = np.random.default_rng(3).standard_normal((steps, SMOKE.count, 3)).astype(np.float32)
    states = [P.initial_state(c)]
    for n in range(steps):
        states.append(P.step(states[-1], noise[n], c))
    return c, noise, states


def test_slots_row_major_and_centred():
    s = S.slot_positions(SMOKE)
    assert s.shape == (6, 3)
    np.testing.assert_allclose(s.mean(0), SMOKE.center, atol=1e-12)
    # row-major over (nx, nz): consecutive slots step along z
    np.testing.assert_allclose(s[1] - s[0], [0.0, 0.0, 0.5])
    np.testing.assert_allclose(s[3] - s[0], [0.5, 0.0, 0.0])


def test_initial_state():
    c = P.make_consts(SMOKE, DT)
    st = P.initial_state(c)
    L = S.life_steps(SMOKE, DT)
    assert L == 10
    k = (L * (np.arange(SMOKE.count) % 5)) // 5
    np.testing.assert_array_equal(np.asarray(c.phase), k)
    slots = np.repeat(S.slot_positions(SMOKE), 5, axis=0)
    expect = slots + np.outer(0.7 * k * DT, [0, 1, 0])
    np.testing.assert_allclose(np.asarray(st.pos), expect, atol=1e-6)
    np.testing.assert_allclose(np.asarray(st.vel), np.tile([0, 0.7, 0], (SMOKE.count, 1)))


def test_count_constant_and_respawn_at_slots():
    c, noise, states = run(25)
    L = int(c.life_steps)
    slots = np.repeat(S.slot_positions(SMOKE), 5, axis=0)
    phase = np.asarray(c.phase)
    resets = 0
    for n in range(1, 26):
        st = states[n]
        assert st.pos.shape == (SMOKE.count, 3)
        assert np.all(np.isfinite(np.asarray(st.pos)))
        reset = (phase + n) % L == 0
        xi = noise[n - 1]
        spawn = slots + 0.1 * xi * np.array([1.0, 0.0, 1.0])
        np.testing.assert_allclose(np.asarray(st.pos)[reset], spawn[reset], atol=1e-6)
        np.testing.assert_allclose(np.asarray(st.vel)[reset],
                                   np.tile([0, 0.7, 0], (reset.sum(), 1)), atol=1e-6)
        # age counter: 0 exactly on the reset step
        age = np.asarray(P.age(st, c))
        np.testing.assert_allclose(age[reset], 0.0)
        assert np.all(age[~reset] > 0)
        resets += reset.sum()
    # every particle is reset every L steps: 25 steps, 30 particles -> 2 or 3 each
    assert resets in range(2 * SMOKE.count, 3 * SMOKE.count + 1)


def test_update_formula_one_step():
    c = P.make_consts(SMOKE, DT)
    st = P.initial_state(c)
    xi = np.random.default_rng(0).standard_normal((SMOKE.count, 3)).astype(np.float32)
    nxt = P.step(st, xi, c)
    v0 = np.asarray(st.vel, np.float64)
    up = np.array([0, 1.0, 0])
    v = v0 + (0.3 * up - 0.4 * (v0 - 0.7 * up)) * DT + 0.2 * np.sqrt(DT) * xi
    p = np.asarray(st.pos) + v * DT
    keep = (np.asarray(c.phase) + 1) % 10 != 0
    np.testing.assert_allclose(np.asarray(nxt.pos)[keep], p[keep], atol=1e-6)
    np.testing.assert_allclose(np.asarray(nxt.vel)[keep], v[keep], atol=1e-6)


def test_simulate_matches_stepping_and_is_deterministic():
    render = RenderSettings(dt=DT, warmup_steps=7, frames=3, steps_per_frame=2, seed=5)
    c = P.make_consts(SMOKE, DT)
    noise = S.draw_noise(SMOKE, render)
    assert noise.shape == (11, SMOKE.count, 3)
    np.testing.assert_array_equal(noise, S.draw_noise(SMOKE, render))
    out = P.simulate_jit(c, noise, warmup=7, steps_per_frame=2, frames=3)
    st = P.initial_state(c)
    got = []
    for n in range(1, 12):
        st = P.step(st, noise[n - 1], c)
        if n in (7, 9, 11):
            got.append(np.asarray(st.pos))
    np.testing.assert_allclose(np.asarray(out.pos), np.stack(got), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(out.n), [7, 9, 11])


def test_radius_and_fade():
    a = np.array([0.0, 0.15, 0.3, 1.0, 2.5, 3.0])
    r, f = P.radius_and_fade(a, SmokeSettings(radius=0.1, growth=0.2, lifetime=3.0,
                                              fade_in=0.3, fade_out=1.0))
    np.testing.assert_allclose(np.asarray(r), 0.1 + 0.2 * a, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(f), [0, 0.5, 1, 1, 0.5, 0], atol=1e-6)


@pytest.mark.parametrize("frames", [1, 4])
def test_simulate_jit_compiles_once_per_shape(frames):
    c = P.make_consts(SMOKE, DT)
    noise = np.zeros((3 + 2 * (frames - 1), SMOKE.count, 3), np.float32)
    sim = jax.jit(P.simulate, static_argnums=(2, 3, 4))
    out = sim(c, noise, 3, 2, frames)
    assert out.pos.shape == (frames, SMOKE.count, 3)
    # other noise of the same shape adds no program to the cache, and moves the particles
    compiled = sim._cache_size()
    other = sim(c, noise + 1.0, 3, 2, frames)
    assert sim._cache_size() == compiled
    assert np.abs(np.asarray(other.pos) - np.asarray(out.pos)).min() > 0
