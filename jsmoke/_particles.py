"""The particle system (thesis 5.1): fixed capacity, emitted from a grid of slots,
drifting up under buoyancy, drag and jitter, reset on an integer step counter.

The update is pure (`step`) and scanned with `lax.scan` (`simulate`). The normals that drive
it, the slots and the phases are host inputs (`_setup`), so that the GL back end is fed the
same numbers.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._scene import SmokeSettings
from ._setup import life_steps, particle_slots, phases
from ._stored_jit import stored_jit
from ._types import Noise, PerParticle, Positions, Velocities

UP = (0.0, 1.0, 0.0)


class ParticleConsts(NamedTuple):
    """Per-scene constants of the update. slots [N, 3] emitter slot of each particle
    (world); phase [N] int32 step phase k_i; the rest scalars (scene units, seconds)."""
    slots: Positions
    phase: jax.Array
    life_steps: jax.Array      # L = round(T / dt), int32
    dt: jax.Array
    rise_speed: jax.Array
    buoyancy: jax.Array
    drag: jax.Array
    jitter: jax.Array
    spawn_jitter: jax.Array


class ParticleState(NamedTuple):
    """pos [N, 3] world; vel [N, 3] world units / s; n [] int32 steps taken."""
    pos: Positions
    vel: Velocities
    n: jax.Array


def make_consts(smoke: SmokeSettings, dt: float, dtype=jnp.float32) -> ParticleConsts:
    """The update's constants for the scene's smoke, from the shared host inputs (`_setup`)."""
    lsteps = life_steps(smoke, dt)
    slots = particle_slots(smoke)
    phase = phases(smoke, dt)
    f = lambda x: jnp.asarray(x, dtype)
    return ParticleConsts(
        slots=f(slots), phase=jnp.asarray(phase, jnp.int32),
        life_steps=jnp.asarray(lsteps, jnp.int32), dt=f(dt), rise_speed=f(smoke.rise_speed),
        buoyancy=f(smoke.buoyancy), drag=f(smoke.drag), jitter=f(smoke.jitter),
        spawn_jitter=f(smoke.spawn_jitter))


def initial_state(c: ParticleConsts) -> ParticleState:
    """Step 0: p = slot + u * a * up with a = k_i * dt, v = u * up."""
    up = jnp.asarray([UP], c.slots.dtype)   # [1, 3]: broadcasts over particles explicitly
    age = c.phase.astype(c.slots.dtype) * c.dt
    pos = c.slots + (c.rise_speed * age)[:, None] * up
    vel = jnp.broadcast_to(c.rise_speed * up, pos.shape)
    return ParticleState(pos, vel, jnp.asarray(0, jnp.int32))


def step(state: ParticleState, xi: Noise, c: ParticleConsts) -> ParticleState:
    """One step of length c.dt with standard normals xi [N, 3] (MODEL.md section 2)."""
    up = jnp.asarray([UP], state.pos.dtype)   # [1, 3]
    dt = c.dt
    v = state.vel + (c.buoyancy * up - c.drag * (state.vel - c.rise_speed * up)) * dt \
        + c.jitter * jnp.sqrt(dt) * xi
    p = state.pos + v * dt
    n = state.n + 1
    reset = ((c.phase + n) % c.life_steps) == 0
    spawn = c.slots + c.spawn_jitter * xi * jnp.asarray([(1.0, 0.0, 1.0)], xi.dtype)
    p = jnp.where(reset[:, None], spawn, p)
    v = jnp.where(reset[:, None], c.rise_speed * up, v)
    return ParticleState(p, v, n)


def age(state: ParticleState, c: ParticleConsts) -> PerParticle:
    """Age in seconds from the integer counter: ((k_i + n) mod L) * dt."""
    return ((c.phase + state.n) % c.life_steps).astype(c.dt.dtype) * c.dt


def radius_and_fade(a: PerParticle, smoke: SmokeSettings):
    """Billboard half-size r = r0 + g*a (world units) and life fade f(a) in [0, 1]."""
    r = smoke.radius + smoke.growth * a
    f = jnp.clip(a / smoke.fade_in, 0.0, 1.0) * jnp.clip((smoke.lifetime - a) / smoke.fade_out,
                                                         0.0, 1.0)
    return r, f


def simulate(c: ParticleConsts, noise, warmup: int, steps_per_frame: int,
             frames: int) -> ParticleState:
    """Run from step 0 and return the states at steps warmup + f * steps_per_frame for
    f < frames, stacked: pos [F, N, 3], vel [F, N, 3], n [F]. noise [n_last, N, 3], row n-1
    driving step n. One scan for the warm-up, one over frames (compile time does not grow
    with the number of frames)."""
    body = lambda s, xi: (step(s, xi, c), None)
    state = initial_state(c)
    if warmup > 0:
        state, _ = jax.lax.scan(body, state, noise[:warmup])
    if frames == 1:
        return jax.tree.map(lambda x: x[None], state)
    rest = noise[warmup:warmup + (frames - 1) * steps_per_frame]
    rest = rest.reshape((frames - 1, steps_per_frame) + rest.shape[1:])

    def frame(s, xis):
        s, _ = jax.lax.scan(body, s, xis)
        return s, s

    _, states = jax.lax.scan(frame, state, rest)
    return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), state, states)


simulate_jit = stored_jit(simulate, static_argnames=("warmup", "steps_per_frame", "frames"),
                          keep=True)
