"""The particle system on the GPU (MODEL.md 2), stepped by transform feedback as the thesis
does: state (pos, vel) per particle in two buffers, each step a draw of N points from one
into the other through `particle_step.vert`.

Everything that is not the update itself is taken from the shared host inputs exactly as
the JAX path takes them: slots and phases (`_setup.particle_slots`, `_setup.phases`), the
noise rows (`_setup.draw_noise`, row n-1 uploaded for step n); the initial state is formed
in float32 in the order MODEL.md section 2 gives (p = slot + u a up, v = u up).
"""

from __future__ import annotations

import numpy as np

from .._scene import RenderSettings, SmokeSettings
from .._setup import draw_noise, frame_steps, life_steps, particle_slots, phases
from ._glutil import Pool, f32, set_uniforms

_UP = np.array([0.0, 1.0, 0.0], np.float32)


def initial_state(smoke: SmokeSettings, dt: float):
    """(slots [N, 3], phase [N] int32, pos [N, 3], vel [N, 3]) at step 0, float32:
    p = slot + u * (k_i dt) * up, v = u * up."""
    phase = phases(smoke, dt)
    slots = f32(particle_slots(smoke))
    age = phase.astype(np.float32) * np.float32(dt)
    pos = slots + (np.float32(smoke.rise_speed) * age)[:, None] * _UP
    vel = np.broadcast_to(np.float32(smoke.rise_speed) * _UP, pos.shape)
    return slots, phase, pos, vel


class ParticleSim:
    """N particles on the GPU. `advance_to(n)` steps until n steps have been taken;
    `buffer` holds the current state; `splat_vao` draws it as points (pos, phase) for the
    particle pass."""

    def __init__(self, ctx, pool: Pool, step_prog, splat_prog, smoke: SmokeSettings,
                 render: RenderSettings, frames: int):
        dt = render.dt
        self.n = smoke.count
        self.life_steps = life_steps(smoke, dt)
        slots, self.phase, pos, vel = initial_state(smoke, dt)
        state = np.concatenate([pos, vel], axis=1).astype(np.float32)
        last = int(frame_steps(render, frames)[-1])
        self.noise = draw_noise(smoke, render, frames) if last > 0 else \
            np.zeros((0, self.n, 3), np.float32)
        self.state = [pool(ctx.buffer(state.tobytes())), pool(ctx.buffer(reserve=state.nbytes))]
        self.xi = pool(ctx.buffer(reserve=self.n * 12))
        slot_buf = pool(ctx.buffer(slots.tobytes()))
        phase_buf = pool(ctx.buffer(self.phase.tobytes()))
        self._step_vao = [pool(ctx.vertex_array(step_prog, [
            (s, "3f 3f", "in_pos", "in_vel"), (self.xi, "3f", "in_xi"),
            (slot_buf, "3f", "in_slot"), (phase_buf, "i", "in_phase")])) for s in self.state]
        self._splat_vao = [pool(ctx.vertex_array(splat_prog, [
            (s, "3f 12x", "in_pos"), (phase_buf, "i", "in_phase")])) for s in self.state]
        # blend = over: the same points drawn in an order the host writes into `draw_order`
        self.draw_order = pool(ctx.buffer(reserve=self.n * 4))
        self._sorted_vao = [pool(ctx.vertex_array(splat_prog, [
            (s, "3f 12x", "in_pos"), (phase_buf, "i", "in_phase")], self.draw_order, 4))
            for s in self.state]
        self._prog = step_prog
        self._ctx, self._pool, self._phase_buf, self._extra = ctx, pool, phase_buf, {}
        self._cur = 0
        self.step = 0
        set_uniforms(step_prog, u_life_steps=self.life_steps, u_dt=float(np.float32(dt)),
                     u_rise_speed=smoke.rise_speed, u_buoyancy=smoke.buoyancy,
                     u_drag=smoke.drag,
                     # jnp forms jitter * sqrt(dt) first, in float32, then times xi
                     u_jitter_sqrt_dt=float(np.float32(smoke.jitter) * np.sqrt(np.float32(dt))),
                     u_spawn_jitter=smoke.spawn_jitter)

    def advance_to(self, target: int):
        """Step until `target` steps have been taken (a complete framebuffer must be bound:
        GL refuses even a rasterizer-discarded draw without one)."""
        import moderngl

        while self.step < target:
            self.step += 1
            self.xi.write(self.noise[self.step - 1].tobytes())  # row n-1 drives step n
            self._prog["u_step"].value = self.step
            self._step_vao[self._cur].transform(self.state[1 - self._cur],
                                                mode=moderngl.POINTS, vertices=self.n)
            self._cur = 1 - self._cur

    @property
    def splat_vao(self):
        return self._splat_vao[self._cur]

    def draw_points(self, prog):
        """Draw the current state as points (pos, phase) through another program `prog` (the
        opacity pass); its vertex arrays are made on first use."""
        import moderngl

        if id(prog) not in self._extra:
            self._extra[id(prog)] = [self._pool(self._ctx.vertex_array(prog, [
                (s, "3f 12x", "in_pos"), (self._phase_buf, "i", "in_phase")]))
                for s in self.state]
        self._extra[id(prog)][self._cur].render(moderngl.POINTS, vertices=self.n)

    def draw_sorted(self, order: np.ndarray):
        """Draw the current state as points in the order of `order` [N] (particle indices,
        first drawn first): GL blends a draw's fragments in primitive order."""
        import moderngl

        self.draw_order.write(np.ascontiguousarray(order, np.int32).tobytes())
        self._sorted_vao[self._cur].render(moderngl.POINTS, vertices=self.n)

    def positions(self) -> np.ndarray:
        """[N, 3] float32 world positions after `step` steps."""
        data = np.frombuffer(self.state[self._cur].read(), np.float32).reshape(self.n, 6)
        return data[:, :3].copy()
