"""Mutation testing of both back ends: does the fast test suite catch a wrong formula?

    python benchmarks/mutate.py                  # every mutant (~11 min on a 2-core CPU)
    python benchmarks/mutate.py --list           # the mutants, checked (each text occurs once)
    python benchmarks/mutate.py --only gl_spec_ndl --only 'fit_*'   # some (fnmatch patterns)
    python benchmarks/mutate.py --equivalent     # the ones dropped as equivalent: must survive

Each mutant is one plausible wrong formula: (file, exact source text, replacement, name,
the docs/MODEL.md section, the tests that should kill it). One at a time, it is applied to a
temporary copy of the repository (the working tree is never written, so Ctrl-C leaves it
clean), and `python -m pytest -q -x -p no:cacheprovider <its tests>` runs inside the copy
with the copy first on PYTHONPATH (pyproject's `pythonpath = ["."]` puts it first for pytest
too, ahead of the editable install's finder). A mutant whose tests fail (or time out) is
killed; one whose tests pass survived. The table gives each mutant's result, seconds and the
first failing test; the score is killed / total; the exit status is 0 only when every mutant
was killed (1 when one survived, 2 when the tool could not run one).

Before the mutants, a baseline: a probe test in the copy asserts that `jsmoke` and the GL
shaders are imported from the copy (the scenes of `jsmoke.data` may still come through the
editable install from the working tree: no mutant touches them), and the mutants' tests
must pass unmutated, one run per test file set with their -k expressions joined by `or`
(so a kill is the mutant's doing). A -k expression that selects nothing is an error when its
mutant runs (pytest's exit status 5), never a kill. `--no-baseline` skips the baseline.

The tests of a mutant are a fast subset, seconds each, not the whole suite: the formula
tests (tests/test_formulas.py, tests/test_formulas_gl.py) for what they pin, a stage test
file (test_raster, test_particles, test_scao, test_splat_shadow, test_render, test_stability,
test_fit) where the formula lives there, the GL parity tests (tests/test_gl.py, against the
bars of jsmoke/_compare.py) for what only the other back end can check (the GL smoke pass,
the SCAO geometry shader, a JAX-only term of the smoke colour), and tests/test_mutants_extra.py
for what no other fast test pinned (the fit's convergence and identifiability checks, a
back-lit receiver, the depth test's ties).

JAX's persistent compilation cache is used as the tests use it (JSMOKE_CACHE_DIR, default
~/.cache/jsmoke/jax): a mutated program has another HLO, hence another key, so a mutant can
never hit a stale entry; `--cache-dir DIR|off` moves it for the run.

Mutants dropped as equivalent (EQUIVALENT below; `--equivalent` runs them to show that they
survive): the GL billboard's axes swapped (the quad is a square centred on p, kappa depends
on |q| only); the light's aspect dropped from the GL shadow lookup (the light's view is
square, aspect 1.0 exactly); the GL mesh pass's SCAO-mode test written the other way round
(the modes differ only where scao = false, and there both values are 0); the GL hard
shadow test with < instead of <= (they differ only on exact float32 ties z == z_i + bias).
"""

from __future__ import annotations

import argparse
import fnmatch
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# --- test subsets (pytest arguments) --------------------------------------------------------

F = "tests/test_formulas.py"
FGL = "tests/test_formulas_gl.py"
GL = "tests/test_gl.py"
EXTRA = "tests/test_mutants_extra.py"
OVER = "tests/test_over.py"
FALLOFF = "tests/test_falloff.py"
SPOT = "tests/test_spot.py"
OPACITY = "tests/test_opacity.py"
SOFT = "tests/test_soft_weight.py"
WBOIT = "tests/test_wboit.py"
BLEND = "tests/test_shadow_blend.py"
BOUNCE = "tests/test_bounce.py"


def k(files, expr=None) -> tuple:
    """pytest arguments: the files, and -k EXPR when given."""
    files = (files,) if isinstance(files, str) else tuple(files)
    return files + (("-k", expr) if expr else ())


@dataclass(frozen=True)
class Mutant:
    name: str
    section: str        # docs/MODEL.md section
    backend: str        # jax (the JAX path), gl (jsmoke/gl and its shaders), host (inputs both
                        # back ends share: _setup, _mesh, _scao's host half), fit (_fit, _identify)
    file: str           # relative to the repository root
    old: str            # exact text, must occur exactly once
    new: str
    tests: tuple        # pytest arguments
    why: str = ""       # for EQUIVALENT: why no test can kill it


M = Mutant
MUTANTS = (
    # --- §1 scene, camera, light, shadow map ----------------------------------------------------
    M("pixel_centre", "1", "jax", "jsmoke/_camera.py",
      "j = (jnp.arange(width, dtype=view.eye.dtype) + 0.5) / width * 2.0 - 1.0",
      "j = jnp.arange(width, dtype=view.eye.dtype) / width * 2.0 - 1.0",
      k(F, "mesh_shading or blinn_phong")),
    M("image_rows_bottom_up", "1", "jax", "jsmoke/_camera.py",
      "i = 1.0 - (jnp.arange(height, dtype=view.eye.dtype) + 0.5) / height * 2.0",
      "i = (jnp.arange(height, dtype=view.eye.dtype) + 0.5) / height * 2.0 - 1.0",
      k(F, "mesh_shading or blinn_phong")),
    M("shadow_map_rows_top_down", "1", "jax", "jsmoke/_camera.py",
      "sy = c[:, None, None] * view.tan_half_fov",
      "sy = -c[:, None, None] * view.tan_half_fov",
      k("tests/test_raster.py", "orientation")),
    M("fov_not_halved", "1", "host", "jsmoke/_camera.py",
      "np.tan(np.radians(fov_deg) / 2.0)", "np.tan(np.radians(fov_deg))",
      k(F, "billboard or footprint")),
    M("raster_ties_highest_face", "1", "jax", "jsmoke/_raster.py",
      "(z <= far) & (z < best_z)", "(z <= far) & (z <= best_z)",
      k("tests/test_raster.py", "ties")),
    M("raster_no_tie_rule", "1", "jax", "jsmoke/_raster.py",
      "    o = owned.astype(dt)", "    o = jnp.zeros_like(owned).astype(dt)",
      k("tests/test_raster.py", "edge_rule or perpendicular")),
    M("raster_top_right_rule", "1", "jax", "jsmoke/_raster.py",
      "owned = (-ey > 0) | ((ey == 0) & (ex > 0))", "owned = (-ey < 0) | ((ey == 0) & (ex < 0))",
      k("tests/test_raster.py", "edge_rule")),
    M("raster_no_snapping", "1", "jax", "jsmoke/_raster.py",
      "SUBPIXEL = 256", "SUBPIXEL = 4096",
      k("tests/test_raster.py", "snap")),
    M("raster_group_drops_its_last_chunk", "1", "jax", "jsmoke/_raster.py",
      "steps = (jnp.max(count) + chunk - 1) // chunk", "steps = jnp.max(count) // chunk",
      k("tests/test_raster.py", "budgets")),
    M("raster_round_half_up", "1", "jax", "jsmoke/_raster.py",
      "    fx = jnp.round((wx - 0.5) * SUBPIXEL)",
      "    fx = jnp.floor((wx - 0.5) * SUBPIXEL + 0.5)",
      k("tests/test_raster.py", "snap")),
    M("gl_ties_last_drawn", "1", "gl", "jsmoke/gl/_renderer.py",
      'ctx.depth_func = "<"\n        tg.shadow.use(_SHADOW_UNIT)',
      'ctx.depth_func = "<="\n        tg.shadow.use(_SHADOW_UNIT)',
      k(EXTRA, "coincident")),
    M("orbit_cos_sin_swapped", "1", "host", "jsmoke/_setup.py",
      "np.array([math.cos(w), 0.0, math.sin(w)])",
      "np.array([math.sin(w), 0.0, math.cos(w)])",
      k(F, "orbiting")),
    M("gl_shadow_depth_radial", "1", "gl", "jsmoke/gl/shaders/shadow.vert",
      "v_depth = dot(in_pos - u_eye, u_forward);",
      "v_depth = length(in_pos - u_eye);",
      k(GL, "plane_at_known_depth")),
    M("gl_view_depth_radial", "1", "gl", "jsmoke/gl/shaders/mesh.geom",
      "g_depth = dot(w - u_eye, u_forward);",
      "g_depth = length(w - u_eye);",
      k(GL, "parity_depth")),
    M("texel_rows_flipped", "4", "jax", "jsmoke/_shadow.py",
      "t = 0.5 * (ny + 1.0)", "t = 0.5 * (1.0 - ny)",
      k(F, "texel_coords or shadow_taps")),
    M("gl_texel_rows_flipped", "4", "gl", "jsmoke/gl/shaders/shadow_taps.glsl",
      "float t = 0.5 * (y / (zs * u_light_tan_half_fov) + 1.0);",
      "float t = 0.5 * (1.0 - y / (zs * u_light_tan_half_fov));",
      k(FGL, "pcf")),
    M("texel_centre", "4", "jax", "jsmoke/_shadow.py",
      "u = s * size - 0.5", "u = s * size",
      k(F, "texel_coords or shadow_taps")),
    M("gl_texel_centre", "4", "gl", "jsmoke/gl/shaders/shadow_taps.glsl",
      "float u = s * size - 0.5;", "float u = s * size;",
      k(FGL, "pcf")),

    # --- §2 particle update -------------------------------------------------------------------
    M("drag_sign", "2", "jax", "jsmoke/_particles.py",
      "c.buoyancy * up - c.drag * (state.vel - c.rise_speed * up)",
      "c.buoyancy * up + c.drag * (state.vel - c.rise_speed * up)",
      k(F, "particle_update or drag")),
    M("jitter_dt", "2", "jax", "jsmoke/_particles.py",
      "c.jitter * jnp.sqrt(dt) * xi", "c.jitter * dt * xi",
      k(F, "particle_update or jitter")),
    M("spawn_jitter_y", "2", "jax", "jsmoke/_particles.py",
      "xi * jnp.asarray([(1.0, 0.0, 1.0)], xi.dtype)",
      "xi * jnp.asarray([(1.0, 1.0, 1.0)], xi.dtype)",
      k(F, "resets or trajectory")),
    M("reset_off_by_one", "2", "jax", "jsmoke/_particles.py",
      "reset = ((c.phase + n) % c.life_steps) == 0",
      "reset = ((c.phase + state.n) % c.life_steps) == 0",
      k(F, "resets or trajectory")),
    M("initial_age_in_steps", "2", "jax", "jsmoke/_particles.py",
      "age = c.phase.astype(c.slots.dtype) * c.dt",
      "age = c.phase.astype(c.slots.dtype)",
      k(F, "initial_state")),
    M("fade_out_by_fade_in", "2", "jax", "jsmoke/_particles.py",
      "(smoke.lifetime - a) / smoke.fade_out", "(smoke.lifetime - a) / smoke.fade_in",
      k(F, "radius_and_life_fade")),
    M("gl_initial_no_rise", "2", "gl", "jsmoke/gl/_particles.py",
      "pos = slots + (np.float32(smoke.rise_speed) * age)[:, None] * _UP", "pos = slots",
      k(FGL, "particle")),
    M("gl_drag_sign", "2", "gl", "jsmoke/gl/shaders/particle_step.vert",
      "- u_drag * (in_vel - u_rise_speed * up)", "+ u_drag * (in_vel - u_rise_speed * up)",
      k(FGL, "particle")),
    M("gl_position_old_velocity", "2", "gl", "jsmoke/gl/shaders/particle_step.vert",
      "vec3 p = in_pos + v * u_dt;", "vec3 p = in_pos + in_vel * u_dt;",
      k(FGL, "particle")),
    M("gl_spawn_jitter_y", "2", "gl", "jsmoke/gl/shaders/particle_step.vert",
      "in_xi * vec3(1.0, 0.0, 1.0)", "in_xi * vec3(1.0, 1.0, 1.0)",
      k(FGL, "particle")),
    M("gl_reset_off_by_one", "2", "gl", "jsmoke/gl/shaders/particle_step.vert",
      "(in_phase + u_step) % u_life_steps == 0", "(in_phase + u_step - 1) % u_life_steps == 0",
      k(FGL, "particle")),
    M("gl_jitter_dt", "2", "gl", "jsmoke/gl/_particles.py",
      "np.float32(smoke.jitter) * np.sqrt(np.float32(dt))",
      "np.float32(smoke.jitter) * np.float32(dt)",
      k(FGL, "particle")),
    M("phases_unstaggered", "2", "host", "jsmoke/_setup.py",
      "return ((life_steps(smoke, dt) * (i % m)) // m).astype(np.int32)",
      "return (i % m).astype(np.int32)",
      k(F, "phases")),
    M("slots_off_centre", "2", "host", "jsmoke/_setup.py",
      "off_x = (ix.ravel() - (nx - 1) / 2.0) * smoke.spacing",
      "off_x = (ix.ravel() - nx / 2.0) * smoke.spacing",
      k(F, "phases")),
    M("life_steps_truncated", "2", "host", "jsmoke/_setup.py",
      "max(int(round(smoke.lifetime / dt)), 1)", "max(int(smoke.lifetime / dt), 1)",
      k(F, "phases")),
    M("gl_fade_out_by_fade_in", "2", "gl", "jsmoke/gl/shaders/splat.vert",
      "(u_lifetime - a) / u_fade_out", "(u_lifetime - a) / u_fade_in",
      k(GL, "parity_smoke_layer")),
    M("gl_radius_growth_per_step", "2", "gl", "jsmoke/gl/shaders/splat.vert",
      "v_radius = u_radius0 + u_growth * a;", "v_radius = u_radius0 + u_growth * u_dt;",
      k(GL, "parity_smoke_layer")),

    # --- §3 mesh shading ----------------------------------------------------------------------
    M("spec_ndl", "3", "jax", "jsmoke/_shading.py",
      'jnp.power(ndh, mesh["shininess"][f])', 'jnp.power(ndl, mesh["shininess"][f])',
      k(F, "mesh_shading or blinn_phong")),
    M("gl_spec_ndl", "3", "gl", "jsmoke/gl/shaders/mesh.frag",
      "pow(ndh, u_shininess)", "pow(ndl, u_shininess)",
      k(FGL, "blinn_phong")),
    M("ndl_two_sided", "3", "jax", "jsmoke/_shading.py",
      "ndl = jnp.maximum(jnp.sum(n * L, -1), 0.0)", "ndl = jnp.abs(jnp.sum(n * L, -1))",
      k(EXTRA, "back_lit")),
    M("gl_ndl_two_sided", "3", "gl", "jsmoke/gl/shaders/mesh.frag",
      "float ndl = max(dot(n, L), 0.0);", "float ndl = abs(dot(n, L));",
      k(EXTRA, "back_lit")),
    M("normal_not_renormalised", "3", "jax", "jsmoke/_shading.py",
      'n = safe_normalize(jnp.sum(mesh["normals"][f] * b, -2))',
      'n = jnp.sum(mesh["normals"][f] * b, -2)',
      k(F, "mesh_shading")),
    M("gl_normal_not_renormalised", "3", "gl", "jsmoke/gl/shaders/mesh.frag",
      "vec3 n = safe_normalize(g_normal);", "vec3 n = g_normal;",
      k(GL, "parity_mesh_layer")),
    M("spec_unshadowed", "3", "jax", "jsmoke/_shading.py",
      "shaded = (rho * ndl[..., None] + spec[..., None]) * (li * lit[..., None])",
      "shaded = rho * ndl[..., None] * (li * lit[..., None]) + spec[..., None] * li",
      k(F, "mesh_shading")),
    M("gl_spec_unshadowed", "3", "gl", "jsmoke/gl/shaders/mesh.frag",
      "vec3 direct = (u_albedo * ndl + spec) * (u_light_intensity * lit) * sm",
      "vec3 direct = (u_albedo * ndl * (u_light_intensity * lit) + spec * u_light_intensity) * sm",
      k(FGL, "pcf or blinn_phong")),
    M("view_vector_sign", "3", "jax", "jsmoke/_shading.py",
      "V = safe_normalize(-pixel_rays(view, width, height))",
      "V = safe_normalize(pixel_rays(view, width, height))",
      k(F, "mesh_shading or blinn_phong")),
    M("gl_light_vector_sign", "3", "gl", "jsmoke/gl/shaders/mesh.frag",
      "vec3 L = safe_normalize(u_light_pos - g_world);",
      "vec3 L = safe_normalize(g_world - u_light_pos);",
      k(FGL, "blinn_phong")),
    M("rim_threshold", "3", "jax", "jsmoke/_shading.py",
      "jnp.clip(0.7 - jnp.sum(n * V, -1), 0.0, 1.0)",
      "jnp.clip(1.0 - jnp.sum(n * V, -1), 0.0, 1.0)",
      k(F, "mesh_shading or blinn_phong")),
    M("gl_rim_threshold", "3", "gl", "jsmoke/gl/shaders/mesh.frag",
      "float rv = clamp(0.7 - dot(n, V), 0.0, 1.0);",
      "float rv = clamp(1.0 - dot(n, V), 0.0, 1.0);",
      k(GL, "parity_mesh_layer and orbit")),
    M("rim_squared", "3", "jax", "jsmoke/_shading.py",
      "jnp.power(jnp.clip(0.7 - jnp.sum(n * V, -1), 0.0, 1.0), 4)",
      "jnp.power(jnp.clip(0.7 - jnp.sum(n * V, -1), 0.0, 1.0), 2)",
      k(F, "mesh_shading")),
    M("gl_rim_squared", "3", "gl", "jsmoke/gl/shaders/mesh.frag",
      "u_rim * (rv2 * rv2)", "u_rim * rv2",
      k(GL, "parity_mesh_layer and orbit")),
    M("gl_view_vector_from_origin", "3", "gl", "jsmoke/gl/shaders/mesh.frag",
      "vec3 V = safe_normalize(u_eye - g_world);", "vec3 V = safe_normalize(-g_world);",
      k(FGL, "blinn_phong")),
    M("pcf_weights_transposed", "3", "jax", "jsmoke/_shadow.py",
      "[(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv]",
      "[(1 - fu) * (1 - fv), (1 - fu) * fv, fu * (1 - fv), fu * fv]",
      k(F, "shadow_taps or hard_lit or soft_lit")),
    M("gl_pcf_weights_transposed", "3", "gl", "jsmoke/gl/shaders/shadow_taps.glsl",
      "vec4((1.0 - fu) * (1.0 - fv), fu * (1.0 - fv), (1.0 - fu) * fv, fu * fv)",
      "vec4((1.0 - fu) * (1.0 - fv), (1.0 - fu) * fv, fu * (1.0 - fv), fu * fv)",
      k(FGL, "pcf")),
    M("clamp_to_edge_removed", "4", "jax", "jsmoke/_shadow.py",
      "ci = lambda i: jnp.clip(i, 0, size - 1)", "ci = lambda i: i",
      k(F, "clamp_to_edge")),
    M("gl_clamp_to_edge_removed", "4", "gl", "jsmoke/gl/shaders/shadow_taps.glsl",
      "int ia = clamp(int(i0), 0, u_shadow_size - 1);", "int ia = int(i0);",
      k(FGL, "pcf")),
    M("hard_test_bias_sign", "3", "jax", "jsmoke/_shadow.py",
      "taps.z[..., None] <= taps.depths + bias", "taps.z[..., None] <= taps.depths - bias",
      k(F, "hard_lit")),
    M("gl_hard_test_bias_sign", "3", "gl", "jsmoke/gl/shaders/shadow_taps.glsl",
      "lessThanEqual(vec4(taps.z), taps.depths + bias)",
      "lessThanEqual(vec4(taps.z), taps.depths - bias)",
      k(GL, "parity_mesh_layer and default")),

    # --- §3.1 SCAO ----------------------------------------------------------------------------
    M("scao_bend_sign", "3.1", "host", "jsmoke/_scao.py",
      "np.sum(np.cross(n_f, n_k) * t, axis=-1)", "np.sum(np.cross(n_k, n_f) * t, axis=-1)",
      k(F, "hinge or tetrahedron")),
    M("gl_scao_bend_sign", "3.1", "gl", "jsmoke/gl/shaders/scao.glsl",
      "atan(dot(cross(n_f, n_k), t), dot(n_f, n_k))",
      "atan(dot(cross(n_k, n_f), t), dot(n_f, n_k))",
      k(GL, "scao_geometry_shader")),
    M("scao_mean_curvature_2a", "3.1", "host", "jsmoke/_scao.py",
      "h = np.sum(length * beta, axis=-1) / (4.0 * np.where(face_ok, area, 1.0))",
      "h = np.sum(length * beta, axis=-1) / (2.0 * np.where(face_ok, area, 1.0))",
      k(F, "hinge or tetrahedron")),
    M("gl_scao_mean_curvature_2a", "3.1", "gl", "jsmoke/gl/shaders/scao.glsl",
      "return h / (4.0 * area);", "return h / (2.0 * area);",
      k(GL, "scao_geometry_shader")),
    M("scao_gains_swapped", "3.1", "jax", "jsmoke/_scao.py",
      "(1.0 + k_r * jnp.maximum(x, 0.0)) / (1.0 + k_c * jnp.maximum(-x, 0.0))",
      "(1.0 + k_c * jnp.maximum(x, 0.0)) / (1.0 + k_r * jnp.maximum(-x, 0.0))",
      k(F, "ambient_occlusion")),
    M("gl_scao_gains_swapped", "3.1", "gl", "jsmoke/gl/shaders/mesh.frag",
      "(1.0 + u_scao_ridge * max(x, 0.0)) / (1.0 + u_scao_gain * max(-x, 0.0))",
      "(1.0 + u_scao_gain * max(x, 0.0)) / (1.0 + u_scao_ridge * max(-x, 0.0))",
      k(GL, "parity_mesh_layer")),
    M("scao_x_first_corner", "3.1", "jax", "jsmoke/_shading.py",
      'jnp.sum(mesh["scao_x"][f] * frags.bary, -1)', 'mesh["scao_x"][f][..., 0]',
      k(F, "mesh_shading")),
    M("gl_scao_scale_dropped", "3.1", "gl", "jsmoke/gl/shaders/mesh.geom",
      "x_face = u_scao_scale * scao_curvature_of(p, idx);",
      "x_face = scao_curvature_of(p, idx);",
      k(GL, "parity_mesh_layer")),
    M("adjacency_boundary_vertex", "3.1", "host", "jsmoke/_scao.py",
      "o = np.where(neighbour >= 0, third[neighbour], third)", "o = third[neighbour]",
      k(F, "adjacency or hinge")),
    M("scao_scale", "3.1", "host", "jsmoke/_scao.py",
      "_SCALE_FRACTION = 0.02", "_SCALE_FRACTION = 0.01",
      k(F, "hinge or tetrahedron")),
    M("scao_smooth_unweighted", "3.1", "host", "jsmoke/_scao.py",
      "weight = np.bincount(idx, weights=np.repeat(area, 3), minlength=len(v))\n"
      "    total = np.bincount(idx, weights=np.repeat(area * x_face, 3), minlength=len(v))",
      "weight = np.bincount(idx, minlength=len(v)).astype(np.float64)\n"
      "    total = np.bincount(idx, weights=np.repeat(x_face, 3), minlength=len(v))",
      k(F, "hinge")),

    # --- §4 smoke: billboards, external shadow, soft particles, blending ----------------------
    M("kernel_not_squared", "4", "jax", "jsmoke/_splat.py",
      "return jnp.square(jnp.maximum(1.0 - q2, 0.0))", "return jnp.maximum(1.0 - q2, 0.0)",
      k(F, "kernel")),
    M("kernel_not_clamped", "4", "jax", "jsmoke/_splat.py",
      "return jnp.square(jnp.maximum(1.0 - q2, 0.0))", "return jnp.square(1.0 - q2)",
      k(F, "kernel")),
    M("gl_kernel_not_squared", "4", "gl", "jsmoke/gl/shaders/splat.frag",
      "float kappa = k * k;", "float kappa = k;",
      k(GL, "parity_smoke_layer")),
    M("gl_kernel_not_clamped", "4", "gl", "jsmoke/gl/shaders/splat.frag",
      "float k = max(1.0 - q2, 0.0);", "float k = 1.0 - q2;",
      k(GL, "parity_smoke_layer")),
    M("stored_jit_lapack_unbound", "4", "jax", "jsmoke/_stored_jit.py",
      "        linalg.initialize_lapack()", "        pass",
      k("tests/test_stored_jit.py", "read_back_in_a_new_process")),
    M("stored_jit_lapack_never_flagged", "4", "jax", "jsmoke/_stored_jit.py",
      "    return bool(targets & registered) or not registered", "    return False",
      k("tests/test_stored_jit.py", "lapack")),
    M("mesh_store_key_without_the_file", "4", "jax", "jsmoke/_mesh_store.py",
      "        h.update(data)\n", "",
      k("tests/test_mesh_store.py", "changed_file")),
    M("mesh_store_key_without_the_scale", "4", "jax", "jsmoke/_mesh_store.py",
      "                 repr(tuple(map(float, settings.scale))),\n", "",
      k("tests/test_mesh_store.py", "placement")),
    M("mesh_store_key_without_the_scao_mode", "4", "jax", "jsmoke/_mesh_store.py",
      "repr(bool(settings.scao)), repr(scao_mode),", "repr(bool(settings.scao)),",
      k("tests/test_mesh_store.py", "scao_mode")),
    M("mesh_store_read_catches_too_little", "4", "jax", "jsmoke/_mesh_store.py",
      "    except Exception:   # empty, truncated", "    except (OSError, ValueError):   #",
      k("tests/test_mesh_store.py", "unreadable_kept")),
    M("mesh_store_keeps_gltf", "4", "jax", "jsmoke/_mesh_store.py",
      '".off", ".glb")', '".off", ".glb", ".gltf")',
      k("tests/test_mesh_store.py", "self_contained")),
    M("stored_jit_equinox_sentinel_by_value", "4", "jax", "jsmoke/_stored_jit.py",
      'return "equinox.MISSING" if missing is not None and obj is missing else None',
      "return None", k("tests/test_stored_jit.py", "equinox")),
    M("stored_jit_stores_what_the_compilation_cache_read", "4", "jax",
      "jsmoke/_stored_jit.py", "    exe = _compile_fresh(fresh or lower)\n",
      "    exe = lower().compile()\n",
      k("tests/test_stored_jit.py", "read_back_in_a_new_process")),
    M("stored_jit_key_without_settings", "4", "jax", "jsmoke/_stored_jit.py",
      "text = repr((_settings(), name, statics, str(treedef), avals))",
      "text = repr((name, statics, str(treedef), avals))",
      k("tests/test_stored_jit.py", "x64")),
    M("stored_jit_key_without_statics", "4", "jax", "jsmoke/_stored_jit.py",
      "text = repr((_settings(), name, statics, str(treedef), avals))",
      "text = repr((_settings(), name, str(treedef), avals))",
      k("tests/test_stored_jit.py", "new_file")),
    M("wboit_direct_sum_without_depth_weight_square", "8.6", "jax", "jsmoke/_wboit.py",
      "        w = a * a * g[sel][:, None, None]", "        w = a * g[sel][:, None, None]",
      k("tests/test_wboit.py", "uncached")),
    M("uncached_lit_side_without_falloff", "8.6", "jax", "jsmoke/_falloff.py",
      "return v if target is None else v * falloff(x, light_view.eye, target)",
      "return v", k(["tests/test_wboit.py", "tests/test_opacity.py"], "uncached")),
    M("splat_values_chunk_counts_its_padding", "4", "jax", "jsmoke/_splat.py",
      "v = jnp.where(keep.reshape(keep.shape + (1,) * (v.ndim - 1)), v, zero)",
      "v = jnp.where(keep.reshape(keep.shape + (1,) * (v.ndim - 1)), v, zero) "
      "if v.ndim == 3 else v",
      k("tests/test_render.py", "chunk")),
    M("stored_jit_memory_key_without_settings", "4", "jax", "jsmoke/_stored_jit.py",
      "mem_key = (treedef, avals, statics, _settings())",
      "mem_key = (treedef, avals, statics)",
      k("tests/test_stored_jit.py", "in_memory")),
    M("stored_jit_name_without_code", "4", "jax", "jsmoke/_stored_jit.py",
      'f"{fun.__module__}.{fun.__qualname__}@{code}{suffix}"',
      'f"{fun.__module__}.{fun.__qualname__}{suffix}"',
      k("tests/test_stored_jit.py", "lambdas")),
    M("stored_jit_first_run_unchecked", "4", "jax", "jsmoke/_stored_jit.py",
      "            return FirstRunChecked(exe, path, lambda: lower().compile()), False",
      "            return exe, False",
      k("tests/test_stored_jit.py", "first_run")),
    M("splat_chunk_counts_its_padding", "4", "jax", "jsmoke/_splat.py",
      "keep = idx < start + cap", "keep = idx < start + cap + 1",
      k("tests/test_render.py", "chunk")),
    M("footprint_radius", "4", "jax", "jsmoke/_splat.py",
      "2.0 * radius * focal_px(view, height) / zs", "radius * focal_px(view, height) / zs",
      k(F, "footprint")),
    M("billboard_axes_swapped", "4", "jax", "jsmoke/_splat.py",
      "+ sx[..., None] * lead(view.right, 4)\n"
      "                                                  + sy[..., None] * lead(view.up, 4)",
      "+ sx[..., None] * lead(view.up, 4)\n"
      "                                                  + sy[..., None] * lead(view.right, 4)",
      k(F, "billboard")),
    M("gl_billboard_not_facing", "4", "gl", "jsmoke/gl/shaders/splat.geom",
      "vec3 w = p + r * (u_right * q.x + u_up * q.y);",
      "vec3 w = p + r * (u_right * q.x + u_forward * q.y);",
      k(GL, "parity_smoke_layer")),
    M("gl_smoke_depth_radial", "4", "gl", "jsmoke/gl/shaders/splat.geom",
      "float z = dot(p - u_eye, u_forward);", "float z = length(p - u_eye);",
      k(GL, "parity_smoke_layer")),
    M("alpha_without_fade", "4", "jax", "jsmoke/_splat.py",
      "return pt.kernel * fade[:, None, None] * phi", "return pt.kernel * phi",
      k(F, "coverage")),
    M("soft_particle_default_p", "4", "jax", "jsmoke/_splat.py",
      "fade_distance, p: float = 2.0):", "fade_distance, p: float = 3.0):",
      k(F, "coverage or soft_particle")),
    M("soft_particle_sign", "4", "jax", "jsmoke/_splat.py",
      "x = jnp.clip((scene_depth_at - frag_depth) / fade_distance, 0.0, 1.0)",
      "x = jnp.clip((frag_depth - scene_depth_at) / fade_distance, 0.0, 1.0)",
      k(F, "soft_particle")),
    M("soft_particle_branches", "4", "jax", "jsmoke/_splat.py",
      "return jnp.where(x <= 0.5, lo, hi)", "return jnp.where(x <= 0.5, hi, lo)",
      k(F, "soft_particle")),
    M("gl_soft_particle_sign", "4", "gl", "jsmoke/gl/shaders/splat.frag",
      "float x = clamp((z_s - g_depth) / u_fade_distance, 0.0, 1.0);",
      "float x = clamp((g_depth - z_s) / u_fade_distance, 0.0, 1.0);",
      k(GL, "parity_smoke_layer")),
    M("gl_soft_particle_linear", "4", "gl", "jsmoke/gl/shaders/splat.frag",
      "0.5 * (lo * lo) : 1.0 - 0.5 * (hi * hi)", "0.5 * lo : 1.0 - 0.5 * hi",
      k(GL, "parity_smoke_layer")),
    M("soft_lit_bias_sign", "4", "jax", "jsmoke/_shadow.py",
      "soft_step(taps.depths + bias - taps.z[..., None], softness,",
      "soft_step(taps.depths - bias - taps.z[..., None], softness,",
      k(F, "soft_lit")),
    M("soft_lit_at_bias_sign", "4", "jax", "jsmoke/_shadow.py",
      "lit = [w * soft_step(d + bias - z, softness, one_sided)",
      "lit = [w * soft_step(d - bias - z, softness, one_sided)",
      k(F, "soft_lit_at")),
    M("soft_lit_at_always_centred", "8.5", "jax", "jsmoke/_shadow.py",
      "lit = [w * soft_step(d + bias - z, softness, one_sided)",
      "lit = [w * soft_step(d + bias - z, softness)",
      k([F, "tests/test_loop.py"], "soft_lit_at or sided")),
    M("tap_sum_drops_a_tap", "4", "jax", "jsmoke/_shadow.py",
      "return _add_taps(x[..., 0], x[..., 1], x[..., 2], x[..., 3])",
      "return _add_taps(x[..., 0], x[..., 1], x[..., 2], 0.0 * x[..., 3])",
      k(OVER, "parity")),
    # the loop's sums by screen tiles (the patch splat's fragments, binned to tiles)
    M("tiles_box_one_pixel_short", "4", "jax", "jsmoke/_tile_splat.py",
      "hi_c = jnp.clip(jnp.floor(cx + rho + 0.5), -1.0, width + 1.0)",
      "hi_c = jnp.clip(jnp.floor(cx + rho - 1.5), -1.0, width + 1.0)",
      k("tests/test_tile_splat.py", "patch_sums")),
    M("tiles_last_chunk_dropped", "4", "jax", "jsmoke/_tile_splat.py",
      "slot_owners((count + chunk - 1) // chunk, items)", "slot_owners(count // chunk, items)",
      k("tests/test_tile_splat.py", "patch_sums")),
    M("tiles_world_point_at_unit_depth", "4", "jax", "jsmoke/_tile_splat.py",
      "world = (lead(view.eye, 4) + zz[..., None] * (",
      "world = (lead(view.eye, 4) + 1.0 * (",
      k("tests/test_tile_splat.py", "patch_sums")),
    M("tiles_budget_counts_half", "4", "jax", "jsmoke/_tile_splat.py",
      "most_pairs = max(most_pairs, int(n))", "most_pairs = max(most_pairs, int(n) // 2)",
      k("tests/test_tile_splat.py", "budget")),
    M("scan_ahead_inclusive", "8.1", "jax", "jsmoke/_over.py",
      "ahead = jnp.concatenate([jnp.zeros((1, hw), dtype), jnp.cumsum(run, 0)[:-1]])",
      "ahead = jnp.cumsum(run, 0)",
      k(OVER, "scan_is_the_sorted and ties")),
    M("scan_back_to_front", "8.1", "jax", "jsmoke/_over.py",
      "by_rank = jnp.argsort(rank[slot], stable=True)",
      "by_rank = jnp.argsort(-rank[slot], stable=True)",
      k(OVER, "scan_is_the_sorted and pixel")),
    M("opacity_scan_without_self_shadow", "8.4", "jax", "jsmoke/_opacity.py",
      "lit_sum = _over.frame_scan_lit_sum(params, frame, cfg, lit_at=direct_lit_at(",
      "lit_sum = _over.frame_scan_lit_sum(params, frame, cfg, lit_at=None and direct_lit_at(",
      k("tests/test_opacity.py", "uncached_is_the_same and over")),
    M("window_not_clipped_to_patch", "4", "jax", "jsmoke/_splat.py",
      "    if not whole:\n        on = on & (cols",
      "    if False:\n        on = on & (cols",
      k(OVER, "tiles_cover")),
    M("render_caches_fragments", "7", "jax", "jsmoke/_prepare.py",
      'budget = 0 if once and r.fragment_cache_mb == "auto" else r.fragment_cache_mb',
      "budget = r.fragment_cache_mb",
      k("tests/test_scene_cli.py", "caches_no_fragments")),
    M("loop_lit_sum_unweighted", "4", "jax", "jsmoke/_loop.py",
      "values=lambda c, pt, sel: (c, c * weight(pt, sel)))",
      "values=lambda c, pt, sel: (c, c))",
      k("tests/test_loop.py", "additive")),
    M("cache_margin_bias_sign", "4", "jax", "jsmoke/_fragcache.py",
      "jnp.where(ins, t.depths + bias - t.z[..., None], 0.0)",
      "jnp.where(ins, t.depths - bias - t.z[..., None], 0.0)",
      k("tests/test_render.py", "fragment_cache_equals_direct_path")),
    M("gl_soft_lit_bias_sign", "4", "gl", "jsmoke/gl/shaders/shadow_taps.glsl",
      "vec4 m = taps.depths + bias - taps.z;",
      "vec4 m = taps.depths - bias - taps.z;",
      k(GL, "parity_smoke_layer")),
    M("outside_frustum_unlit", "4", "jax", "jsmoke/_shadow.py",
      "return jnp.where(taps.inside, lit, 1.0)", "return jnp.where(taps.inside, lit, 0.0)",
      k("tests/test_splat_shadow.py", "outside_light_frustum")),
    M("gl_center_mode_unlit", "4", "gl", "jsmoke/gl/shaders/splat.vert",
      "v_lit = u_lit_mode == 2 ? soft_lit(shadow_taps(in_pos), u_bias, u_softness) : 1.0;",
      "v_lit = 1.0;",
      k(GL, "parity_smoke_layer and box_sphere")),
    M("ambient_shadowed", "4", "jax", "jsmoke/_render.py",
      "light = params.smoke_ambient * cov_sum[..., None]",
      "light = params.smoke_ambient * lit_sum[..., None]",
      k(GL, "parity_smoke_layer and default")),
    M("gl_ambient_shadowed", "4", "gl", "jsmoke/gl/shaders/splat.frag",
      "u_smoke_albedo * (u_smoke_ambient + u_lit_gain * u_light_intensity * (lit * f))",
      "u_smoke_albedo * (u_smoke_ambient + u_lit_gain * u_light_intensity * f) * lit",
      k(GL, "parity_smoke_layer")),
    M("gl_blend_over", "4", "gl", "jsmoke/gl/_renderer.py",
      "ctx.blend_func = moderngl.SRC_ALPHA, moderngl.ONE",
      "ctx.blend_func = moderngl.SRC_ALPHA, moderngl.ONE_MINUS_SRC_ALPHA",
      k(GL, "parity_smoke_layer")),
    M("eight_bit_floor", "4", "host", "jsmoke/_io.py",
      "return np.round(255.0 * np.clip(np.asarray(img, np.float64), 0.0, 1.0))",
      "return np.floor(255.0 * np.clip(np.asarray(img, np.float64), 0.0, 1.0))",
      k(F, "eight_bit")),

    # --- §5 what is differentiated: the fit's convergence and identifiability checks --------
    M("lit_sum_jvp_sign", "5", "jax", "jsmoke/_shadow.py",
      "-sig * (1.0 - sig) * margin / (s * s)", "sig * (1.0 - sig) * margin / (s * s)",
      k("tests/test_render.py", "fragment_cache_equals_direct_path")),
    M("opacity_jvp_without_transmittance_slope", "5", "jax", "jsmoke/_opacity.py",
      "return val * t * a, dval_d * t * a + val * dta, dval_s * t * a",
      "return val * t * a, dval_d * t * a, dval_s * t * a",
      k(OPACITY, "gradient_with_opacity_shadows")),
    M("opacity_wboit_jvp_without_shadow_slope", "5", "jax", "jsmoke/_opacity.py",
      "return jnp.stack([w, w * v, dw, dw * v + w * dv_d, w * dv_s], -1)",
      "return jnp.stack([w, w * v, dw, dw * v, w * dv_s], -1)",
      k(WBOIT, "wboit_gradient_with_opacity_maps_and_falloff")),
    M("gpu_kernel_jvp_sign", "5", "jax", "jsmoke/_litsum_gpu.py",
      "jnp.sum(w * (-sig * (1.0 - sig) * m * dfac), axis=1)",
      "jnp.sum(w * (sig * (1.0 - sig) * m * dfac), axis=1)",
      k("tests/test_render.py", "gpu_lit_sum_kernel")),
    M("fit_stall_share_inverted", "5", "fit", "jsmoke/_identify.py",
      "if decrease > STALL_SHARE and removable > STALL_FLOOR:",
      "if decrease < STALL_SHARE and removable > STALL_FLOOR:",
      k(EXTRA, "stall")),
    M("fit_stall_floor_inverted", "5", "fit", "jsmoke/_identify.py",
      "if decrease > STALL_SHARE and removable > STALL_FLOOR:",
      "if decrease > STALL_SHARE and removable < STALL_FLOOR:",
      k(EXTRA, "stall")),
    M("fit_stall_step_inverted", "5", "fit", "jsmoke/_identify.py",
      "if excess[worst] > 1.0:", "if excess[worst] < 1.0:",
      k(EXTRA, "stall")),
    M("fit_standard_error_inverted", "5", "fit", "jsmoke/_identify.py",
      "if se[i] > STANDARD_ERROR_MAX:", "if se[i] < STANDARD_ERROR_MAX:",
      k(EXTRA, "identifiability")),
    M("fit_residual_variance", "5", "fit", "jsmoke/_identify.py",
      "s2 = 2.0 * loss / dof if dof > 0 else 0.0", "s2 = loss / dof if dof > 0 else 0.0",
      k(EXTRA, "identifiability")),
    M("fit_se_over_all_directions", "5", "fit", "jsmoke/_identify.py",
      "keep = s >= SINGULAR_RTOL * smax if smax > 0 else np.zeros(s.shape, bool)",
      "keep = s > 0",
      k(EXTRA, "identifiability")),
    M("fit_column_test_inverted", "5", "fit", "jsmoke/_identify.py",
      "if not rel_col[i] >= COLUMN_RTOL:", "if rel_col[i] >= COLUMN_RTOL:",
      k(EXTRA, "identifiability")),
    M("fit_singular_test_inverted", "5", "fit", "jsmoke/_identify.py",
      "if ratio >= SINGULAR_RTOL:\n            continue",
      "if ratio < SINGULAR_RTOL:\n            continue",
      k(EXTRA, "identifiability")),
    M("fit_dominant_share_inverted", "5", "fit", "jsmoke/_identify.py",
      "if w[top] >= DOMINANT_SHARE:", "if w[top] < DOMINANT_SHARE:",
      k(EXTRA, "identifiability")),
    M("fit_freeze_tolerance_sign", "5", "fit", "jsmoke/_fit.py",
      "tol = FREEZE_LOSS_RTOL * base + FREEZE_LOSS_ATOL * res.loss_init",
      "tol = FREEZE_LOSS_RTOL * base - FREEZE_LOSS_ATOL * res.loss_init",
      k(EXTRA, "freeze")),
    M("fit_freeze_check_inverted", "5", "fit", "jsmoke/_fit.py",
      "if abs(moved - base) <= tol:", "if abs(moved - base) > tol:",
      k(EXTRA, "freeze")),
    M("fit_structural_freeze_dropped", "5", "fit", "jsmoke/_fit.py",
      'if n in directions or reasons.get(n, "").startswith("a singular value"):',
      "if n in directions:",
      k(EXTRA, "freeze")),
    M("fit_worse_than_sign", "5", "fit", "jsmoke/_fit.py",
      "return loss > best + FREEZE_LOSS_RTOL * best",
      "return loss > best - FREEZE_LOSS_RTOL * best",
      k("tests/test_fit.py", "refit_worse")),

    # --- §6 known limits (kept tested) ------------------------------------------------------
    M("softness_floor_dropped", "6", "jax", "jsmoke/_shadow.py",
      "    return jax.nn.sigmoid(margin / jnp.maximum(softness, SOFTNESS_FLOOR))",
      "    return jax.nn.sigmoid(margin / softness)",
      k("tests/test_stability.py", "soft_lit_gradient_is_finite")),

    # --- §7 where jsmoke completes the text -------------------------------------------------
    M("scao_boundary_rule_dropped", "7.1", "host", "jsmoke/_scao.py",
      "bend_ok = (opposite_idx != third_idx) & (0.5 * twice_area_k > area_tol)",
      "bend_ok = (0.5 * twice_area_k > area_tol)",
      k(F, "hinge")),
    M("gl_scao_boundary_rule_dropped", "7.1", "gl", "jsmoke/gl/shaders/scao.glsl",
      "if (open_edge || !(0.5 * twice_area_k > u_area_tol)) return 0.0;",
      "if (!(0.5 * twice_area_k > u_area_tol)) return 0.0;",
      k(GL, "scao_geometry_shader")),
    M("non_manifold_same_way_first", "7.2", "host", "jsmoke/_scao.py",
      "neighbour = np.where(opposite_way >= 0, opposite_way, same_way)",
      "neighbour = np.where(same_way >= 0, same_way, opposite_way)",
      k("tests/test_scao.py", "non_manifold")),
    M("crease_rule_dropped", "7.3", "host", "jsmoke/_mesh.py",
      "keep = valid & (cos >= np.cos(np.radians(crease_deg)) - 1e-9)", "keep = valid",
      k(F, "crease")),
    M("crease_degrees_as_radians", "7.3", "host", "jsmoke/_mesh.py",
      "np.cos(np.radians(crease_deg))", "np.cos(crease_deg)",
      k(F, "crease")),
    M("crease_unweighted", "7.3", "host", "jsmoke/_mesh.py",
      'np.einsum("fkw,fkwc->fkc", keep * area2[np.where(valid, around, 0)], nb)',
      'np.einsum("fkw,fkwc->fkc", keep * 1.0, nb)',
      k(F, "crease")),
    M("frame_steps_late", "7.4", "host", "jsmoke/_setup.py",
      "render.warmup_steps + np.arange(frames) * render.steps_per_frame",
      "render.warmup_steps + np.arange(1, frames + 1) * render.steps_per_frame",
      k(F, "frame_steps")),
    M("orbit_time_in_steps", "7.4", "host", "jsmoke/_setup.py",
      "w = o.angular_speed * step * scene.render.dt", "w = o.angular_speed * step",
      k(F, "orbiting")),
    M("simulate_noise_row", "7.4", "jax", "jsmoke/_particles.py",
      "rest = noise[warmup:warmup + (frames - 1) * steps_per_frame]",
      "rest = noise[warmup - 1:warmup - 1 + (frames - 1) * steps_per_frame]",
      k("tests/test_particles.py", "simulate_matches")),
    M("gl_noise_row", "7.4", "gl", "jsmoke/gl/_particles.py",
      "self.noise[self.step - 1]", "self.noise[self.step % len(self.noise)]",
      k(FGL, "particle")),
    M("empty_texels_zero", "7.6", "gl", "jsmoke/gl/_renderer.py",
      "tg.shadow_fbo.clear(float(light.far), 0.0, 0.0, 0.0, depth=1.0)",
      "tg.shadow_fbo.clear(1.0, 0.0, 0.0, 0.0, depth=1.0)",
      k(GL, "plane_at_known_depth")),
    M("gl_empty_view_depth_one", "7.6", "gl", "jsmoke/gl/_renderer.py",
      "tg.depth_fbo.clear(float(cam.far), 0.0, 0.0, 0.0)",
      "tg.depth_fbo.clear(1.0, 0.0, 0.0, 0.0)",
      k(GL, "layers_and_parameters")),
    M("empty_pixels_inf", "7.6", "jax", "jsmoke/_raster.py",
      "depth = jnp.where(empty, views[i].far, bz)", "depth = jnp.where(empty, inf, bz)",
      k("tests/test_raster.py", "linear_light_depth")),
    # --- §8 the rungs that absorb (beyond the thesis) ---------------------------------------
    M("over_front_includes_self", "8.1", "jax", "jsmoke/_over.py",
      "t = jnp.exp(-density * cache.front)",
      "t = jnp.exp(-density * (cache.front + cache.cov))",
      # the cached weights are used only where something shadows (four_particles has no
      # caster: its lit sum is 1 - T)
      k(OVER, "tied_depths")),
    M("over_transmittance_halved", "8.1", "jax", "jsmoke/_over.py",
      "return jnp.exp(-params.density * frame.smoke.coverage_sum)",
      "return jnp.exp(-0.5 * params.density * frame.smoke.coverage_sum)",
      k(OVER, "four_particles")),
    M("gl_over_opacity_is_tau", "8.1", "gl", "jsmoke/gl/shaders/splat.frag",
      "vec4 o = u_over ? vec4((1.0 - exp(-alpha)) * c, 1.0 - exp(-alpha)) : vec4(c, alpha);",
      "vec4 o = u_over ? vec4(alpha * c, alpha) : vec4(c, alpha);",
      k(OVER, "four_particles")),
    M("falloff_inverse_distance", "8.2", "jax", "jsmoke/_falloff.py",
      "return jnp.sum(d0 * d0) / jnp.maximum(jnp.sum(d * d, -1), DIST2_FLOOR)",
      "return jnp.sqrt(jnp.sum(d0 * d0) / jnp.maximum(jnp.sum(d * d, -1), DIST2_FLOOR))",
      k(FALLOFF, "hand_computed")),
    M("gl_falloff_inverse_distance", "8.2", "gl", "jsmoke/gl/shaders/falloff.glsl",
      "float f = u_falloff_dist != 0 ? u_falloff_d2 / max(dot(d, d), 1e-12) : 1.0;",
      "float f = u_falloff_dist != 0 ? sqrt(u_falloff_d2 / max(dot(d, d), 1e-12)) : 1.0;",
      k(FALLOFF, "hand_computed")),
    M("spot_ramp_in_cos", "8.2", "jax", "jsmoke/_falloff.py",
      "inner = jnp.where(ramp, (c.cutoff - theta) * c.inv_width, 1.0)",
      "inner = jnp.where(ramp, (cos - c.cos_cutoff) / (c.cos_beam - c.cos_cutoff), 1.0)",
      k(SPOT, "hand_computed")),
    M("gl_spot_ramp_in_cos", "8.2", "gl", "jsmoke/gl/shaders/falloff.glsl",
      "return (u_spot_cutoff - acos_refined(c)) * u_spot_inv_width;",
      "return (c - u_spot_cos_cutoff) / (u_spot_cos_beam - u_spot_cos_cutoff);",
      k(SPOT, "parity_per_buffer and additive")),
    M("over_lit_gain_dropped", "8.3", "jax", "jsmoke/_over.py",
      "+ lead(params.lit_gain * frame.light_intensity, 3) * lit[..., None]",
      "+ lead(frame.light_intensity, 3) * lit[..., None]",
      k(OVER, "gradient_every_parameter")),
    M("gl_lit_gain_dropped", "8.3", "gl", "jsmoke/gl/shaders/splat.frag",
      "vec3 c = u_smoke_albedo * (u_smoke_ambient + u_lit_gain * u_light_intensity * (lit * f));",
      "vec3 c = u_smoke_albedo * (u_smoke_ambient + u_light_intensity * (lit * f));",
      k(WBOIT, "parity_accumulation")),
    M("opacity_without_density", "8.4", "jax", "jsmoke/_opacity.py",
      "s = jnp.exp(-density * frags.opacity)",
      "s = jnp.exp(-frags.opacity)",
      k(OPACITY, "parity_per_buffer")),    # the by-hand tests pin O, not S
    M("opacity_direct_sum_without_shadow", "8.4", "jax", "jsmoke/_opacity.py",
      "return lambda x: jnp.exp(-params.density * opacity_at(light, maps, x)) * lit_f(x)",
      "return lambda x: lit_f(x)", k(OPACITY, "uncached")),
    M("opacity_nearest_layer", "8.4", "jax", "jsmoke/_opacity.py",
      "o = o + b * ((1.0 - frac) * padded[k, j, i] + frac * padded[k + 1, j, i])",
      "o = o + b * padded[k + 1, j, i]",
      k(OPACITY, "by_hand")),
    M("gl_opacity_without_density", "8.4", "gl", "jsmoke/gl/shaders/splat.frag",
      "lit *= exp(-u_density * opacity_at(sp));   // the smoke's shadow",
      "lit *= exp(-opacity_at(sp));   // the smoke's shadow",
      k(OPACITY, "parity_per_buffer")),
    M("gl_opacity_nearest_layer", "8.4", "gl", "jsmoke/gl/shaders/opacity_taps.glsl",
      "return (1.0 - frac) * opacity_layer(k, t) + frac * opacity_layer(k + 1, t);",
      "return opacity_layer(k + 1, t);",
      k(OPACITY, "parity_per_buffer")),    # the wall lies beyond the last layer
    M("deep_front_at_centre", "8.4", "jax", "jsmoke/_opacity.py",
      'front = front.at[idx].min((z - r).reshape(-1), mode="drop")',
      'front = front.at[idx].min(z.reshape(-1), mode="drop")',
      k(OPACITY, "deep and by_hand")),
    M("gl_deep_front_at_centre", "8.4", "gl", "jsmoke/gl/shaders/opacity_extent.frag",
      "o_extent = vec4(g_z - g_radius, -(g_z + g_radius), 0.0, 0.0);",
      "o_extent = vec4(g_z, -(g_z + g_radius), 0.0, 0.0);",
      k(OPACITY, "deep and wall_by_hand")),
    M("gl_deep_layers_from_zero", "8.4", "gl", "jsmoke/gl/shaders/opacity.frag",
      "float d = d0 + float(i + 1) * u_opacity_step;",
      "float d = float(i + 1) * u_opacity_step;",
      k(OPACITY, "deep and wall_by_hand")),
    M("one_sided_gain_one", "8.5", "jax", "jsmoke/_shadow.py",
      "return jnp.minimum(margin, 0.0), 2.0",
      "return jnp.minimum(margin, 0.0), 1.0",
      k(SOFT, "hand_made_taps")),
    M("gl_one_sided_max", "8.5", "gl", "jsmoke/gl/shaders/shadow_taps.glsl",
      "if (u_one_sided) m = min(m, vec4(0.0));",
      "if (u_one_sided) m = max(m, vec4(0.0));",
      k(SOFT, "parity_per_buffer")),
    M("blend_point_mirrored", "4", "jax", "jsmoke/_shadow.py",
      "return world * (1 - b) + centre[:, None, None, :] * b",
      "return world * b + centre[:, None, None, :] * (1 - b)",
      k(BLEND, "by_hand")),
    M("gl_blend_point_mirrored", "4", "gl", "jsmoke/gl/shaders/splat.frag",
      "g_world * (1.0 - u_shadow_blend) + g_centre * u_shadow_blend : g_world;",
      "g_world * u_shadow_blend + g_centre * (1.0 - u_shadow_blend) : g_world;",
      k(BLEND, "parity_per_buffer and additive and not uncached and not falloff")),
    M("wboit_weight_square", "8.6", "jax", "jsmoke/_oit_weight.py",
      "return jnp.clip(10.0 / (1e-5 + u * u * u + v3 * v3), 1e-2, 3e3)",
      "return jnp.clip(10.0 / (1e-5 + u * u + v3 * v3), 1e-2, 3e3)",
      k(WBOIT, "eq_8")),
    M("gl_wboit_no_depth_weight", "8.6", "gl", "jsmoke/gl/shaders/splat.frag",
      "float w = a * depth_weight(g_depth);",
      "float w = a;",
      k(WBOIT, "parity_accumulation or parity_sees_the_weight")),
    M("bounce_at_transmittance", "8.7", "jax", "jsmoke/_bounce.py",
      "(bounce_gain * (1.0 - transmittance))", "(bounce_gain * transmittance)",
      k(BOUNCE, "by_hand")),
    M("bounce_edge_skipped", "8.7", "jax", "jsmoke/_bounce.py",
      "return np.where(j >= n, 2 * n - 1 - j, j)", "return np.where(j >= n, 2 * n - 2 - j, j)",
      k(BOUNCE, "gaussian_filter")),
    M("bounce_short_taps", "8.7", "jax", "jsmoke/_bounce.py",
      "r = int(math.ceil(3.0 * sigma))", "r = int(math.ceil(2.0 * sigma))",
      k(BOUNCE, "gaussian_filter")),
    M("gl_bounce_without_albedo", "8.7", "gl", "jsmoke/gl/shaders/bounce.frag",
      "o_color = vec4(u_gain * (1.0 - t) * u_albedo * blurred, 0.0);",
      "o_color = vec4(u_gain * (1.0 - t) * blurred, 0.0);",
      k(BOUNCE, "parity")),
    M("gl_bounce_edge_skipped", "8.7", "gl", "jsmoke/gl/shaders/bounce.frag",
      "if (i < 0) i = -i - 1;", "if (i < 0) i = -i;",
      k(BOUNCE, "parity")),
    M("gl_bounce_one_axis", "8.7", "gl", "jsmoke/gl/_renderer.py",
      "set_uniforms(self._bounce, u_axis=1 if compose else 0, u_compose=compose)",
      "set_uniforms(self._bounce, u_axis=0, u_compose=compose)",
      k(BOUNCE, "parity")),
)

# Mutants that no test can kill, because they compute the same numbers on every input the
# code can be given; `--equivalent` runs them (each must survive its tests, the strongest
# subset for its stage) to show that they still are. The module docstring lists them.
EQUIVALENT = (
    M("gl_billboard_axes_swapped", "4", "gl", "jsmoke/gl/shaders/splat.geom",
      "vec3 w = p + r * (u_right * q.x + u_up * q.y);",
      "vec3 w = p + r * (u_up * q.x + u_right * q.y);",
      k(GL, "parity_smoke_layer"),
      why="the quad is a square centred on p: the same fragments are drawn, each with the "
          "same world point w and the same |q|, and kappa depends on |q| only"),
    M("gl_light_aspect_dropped", "4", "gl", "jsmoke/gl/shaders/shadow_taps.glsl",
      "x / (zs * u_light_tan_half_fov * u_light_aspect)", "x / (zs * u_light_tan_half_fov)",
      k((FGL, GL), "pcf or blinn_phong or parity"),
      why="the shadow map is square: _setup.light_view makes the light's view with aspect "
          "1, so the factor is 1.0 exactly"),
    M("gl_scao_mode_test_reversed", "3.1", "gl", "jsmoke/gl/shaders/mesh.geom",
      "g_scao_x = u_scao_mode == 2 ? corner.w : x_face;",
      "g_scao_x = u_scao_mode == 1 ? x_face : corner.w;",
      k(GL, "parity_mesh_layer"),
      why="the modes differ only where scao = false (mode 0): there x_face is 0 and the "
          "host's corner value is 0 too (_mesh.load_meshes writes zeros)"),
    M("gl_hard_test_strict", "3", "gl", "jsmoke/gl/shaders/shadow_taps.glsl",
      "lessThanEqual(vec4(taps.z), taps.depths + bias)",
      "lessThan(vec4(taps.z), taps.depths + bias)",
      k((FGL, GL), "pcf or blinn_phong or parity_mesh_layer"),
      why="<= and < differ only where z == z_i + bias exactly in float32; with bias > 0 a "
          "receiver's own depth is never there, and another occluder's only by accident "
          "(a measure-zero set: no scene has one)"),
)

# The probe the baseline runs in the copy: jsmoke and the shaders must come from there.
PROBE = '''
import os
from pathlib import Path

import jsmoke
from jsmoke.gl import _shaders


def test_jsmoke_is_imported_from_the_copy():
    copy = Path(os.environ["JSMOKE_MUTATE_COPY"]).resolve()
    assert Path(jsmoke.__file__).resolve().is_relative_to(copy), jsmoke.__file__
    assert Path(_shaders.SHADER_DIR).resolve().is_relative_to(copy), _shaders.SHADER_DIR
'''


# --- running ----------------------------------------------------------------------------------

def tracked_files(root: Path) -> list[str]:
    """The files of the working tree (tracked, and untracked ones git does not ignore);
    everything but the usual clutter when this is not a git checkout."""
    try:
        out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=root,
                             capture_output=True, check=True).stdout
        return [p for p in out.decode().split("\0") if p and (root / p).is_file()]
    except (OSError, subprocess.CalledProcessError):
        skip = {".git", ".venv", "__pycache__", "test-failures", ".pytest_cache", "build"}
        return [str(p.relative_to(root)) for p in root.rglob("*")
                if p.is_file() and not skip & set(p.relative_to(root).parts)]


def copy_tree(root: Path, dest: Path):
    for rel in tracked_files(root):
        target = dest / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(root / rel, target)


def check_mutant(m: Mutant, root: Path = ROOT) -> str | None:
    """Why the mutant cannot be applied (its text must occur exactly once), or None."""
    path = root / m.file
    if not path.is_file():
        return f"{m.file}: no such file"
    n = path.read_text().count(m.old)
    if n != 1:
        return f"{m.file}: the text to replace occurs {n} times, not once: {m.old!r}"
    if m.old == m.new:
        return "the replacement is the text itself"
    return None


def run_pytest(copy: Path, args: tuple, env: dict, timeout: float):
    """(outcome, seconds, first failing test or '', output) of one pytest run in the copy.
    outcome: 'pass', 'fail', 'timeout', 'no tests' or 'error (rc N)'."""
    cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *args]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=copy, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        return "timeout", time.perf_counter() - t0, "", ""
    except BaseException:  # Ctrl-C: take the test run down with us
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise
    dt = time.perf_counter() - t0
    first = next((ln.split(" - ")[0] for ln in out.splitlines()
                  if ln.startswith(("FAILED ", "ERROR "))), "")
    rc = proc.returncode
    outcome = {0: "pass", 1: "fail", 2: "fail", 5: "no tests"}.get(rc, f"error (rc {rc})")
    if rc == 2 and not first:  # interrupted without a failing test: show why
        first = next((ln for ln in out.splitlines() if "rror" in ln), out[-200:])
    return outcome, dt, first, out


def make_env(copy: Path, cache_dir: str | None) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(copy)] + [p for p in
                                         env.get("PYTHONPATH", "").split(os.pathsep) if p])
    env["PYTHONDONTWRITEBYTECODE"] = "1"   # no .pyc of a mutant can outlive it
    env["JSMOKE_MUTATE_COPY"] = str(copy)
    # each mutant is new source, so a stored executable would never be read again
    env["JSMOKE_STORED_EXECUTABLES"] = "off"
    if cache_dir is not None:
        env["JSMOKE_CACHE_DIR"] = cache_dir
    return env


def baseline_runs(mutants) -> list[tuple]:
    """The unmutated runs that cover every mutant's tests: one a set of files, with the
    mutants' -k expressions joined by `or` (no -k where one mutant takes the whole files).
    A subset that selects nothing is caught when its mutant runs (pytest's exit status 5)."""
    groups: dict = {}
    for m in mutants:
        files = m.tests[:m.tests.index("-k")] if "-k" in m.tests else m.tests
        expr = m.tests[m.tests.index("-k") + 1] if "-k" in m.tests else None
        groups.setdefault(files, []).append(expr)
    runs = []
    for files, exprs in groups.items():
        if None in exprs:
            runs.append(files)
        else:
            runs.append(files + ("-k", " or ".join(f"({e})" for e in dict.fromkeys(exprs))))
    return runs


def select(patterns, pool=MUTANTS) -> list[Mutant]:
    if not patterns:
        return list(pool)
    pats = [p for arg in patterns for p in arg.split(",") if p]
    chosen = [m for m in pool if any(fnmatch.fnmatchcase(m.name, p) for p in pats)]
    unknown = [p for p in pats if not any(fnmatch.fnmatchcase(m.name, p) for m in pool)]
    if unknown:
        sys.exit(f"mutate: no mutant matches {', '.join(unknown)} (see --list)")
    return chosen


def summary_counts(mutants) -> str:
    by = {}
    for m in mutants:
        by.setdefault(m.section, {}).setdefault(m.backend, 0)
        by[m.section][m.backend] += 1
    key = lambda s: tuple(int(x) for x in s.split("."))
    return "\n".join(f"  §{s:<4} " + ", ".join(f"{b} {n}" for b, n in sorted(by[s].items()))
                     for s in sorted(by, key=key))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", action="append", metavar="NAME",
                    help="run only the mutants matching NAME (fnmatch pattern; repeatable, "
                         "or comma-separated)")
    ap.add_argument("--list", action="store_true", help="list the mutants (and check them)")
    ap.add_argument("--timeout", type=float, default=600.0,
                    help="seconds per pytest run (default 600); a timeout counts as a kill")
    ap.add_argument("--no-baseline", action="store_true",
                    help="skip the unmutated runs of each test subset")
    ap.add_argument("--cache-dir", default=None,
                    help="JSMOKE_CACHE_DIR for the runs (default: as the environment has it)")
    ap.add_argument("--equivalent", action="store_true",
                    help="run the mutants dropped as equivalent instead: each must survive")
    args = ap.parse_args(argv)
    pool = EQUIVALENT if args.equivalent else MUTANTS
    mutants = select(args.only, pool)

    bad = [(m.name, why) for m in mutants if (why := check_mutant(m))]
    names = [m.name for m in MUTANTS + EQUIVALENT]
    dups = sorted({n for n in names if names.count(n) > 1})
    if args.list:
        for m in mutants:
            print(f"{m.name:<32} §{m.section:<4} {m.backend:<5} {m.file:<38} "
                  f"{' '.join(m.tests)}")
            if m.why:
                print(f"{'':<32} equivalent: {m.why}")
        print(f"\n{len(mutants)} mutants; by MODEL.md section and back end:")
        print(summary_counts(mutants))
    for name, why in bad:
        print(f"mutate: {name}: {why}", file=sys.stderr)
    if dups:
        print(f"mutate: duplicate names: {', '.join(dups)}", file=sys.stderr)
    if bad or dups:
        return 2
    if args.list:
        return 0

    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="jsmoke-mutate-") as tmp:
        copy = Path(tmp) / "repo"
        copy_tree(ROOT, copy)
        env = make_env(copy, args.cache_dir)
        print(f"copy of {ROOT} in {copy}; {len(mutants)} mutant(s); python {sys.executable}")

        if not args.no_baseline:
            probe = copy / "tests" / "test_zz_mutate_probe.py"
            probe.write_text(PROBE)
            outcome, dt, first, out = run_pytest(copy, (str(probe.relative_to(copy)),), env,
                                                 args.timeout)
            probe.unlink()
            if outcome != "pass":
                print(out[-3000:])
                print("mutate: the copy's jsmoke is not the one imported", file=sys.stderr)
                return 2
            print(f"baseline: jsmoke and its shaders import from the copy ({dt:.1f} s)")
            for tests in baseline_runs(mutants):
                outcome, dt, first, out = run_pytest(copy, tests, env, args.timeout)
                print(f"baseline: {outcome:<8} {dt:6.1f} s  {' '.join(tests)}", flush=True)
                if outcome != "pass":
                    print(out[-3000:])
                    print("mutate: the tests fail (or select nothing) unmutated",
                          file=sys.stderr)
                    return 2
        t_mut = time.perf_counter()

        rows = []
        for i, m in enumerate(mutants, 1):
            target = copy / m.file
            pristine = (ROOT / m.file).read_text()
            target.write_text(pristine.replace(m.old, m.new, 1))
            try:
                outcome, dt, first, out = run_pytest(copy, m.tests, env, args.timeout)
            finally:
                target.write_text(pristine)
            result = {"fail": "killed", "timeout": "killed (timeout)",
                      "pass": "SURVIVED"}.get(outcome, outcome)
            rows.append((m, result, dt, first))
            print(f"[{i:>2}/{len(mutants)}] {m.name:<32} {result:<16} {dt:6.1f} s  {first}",
                  flush=True)
        t_end = time.perf_counter()

    print()
    head = f"{'mutant':<32} {'§':<5} {'back end':<8} {'result':<16} {'s':>6}  killed by"
    print(head)
    print("-" * len(head))
    for m, result, dt, first in rows:
        print(f"{m.name:<32} {m.section:<5} {m.backend:<8} {result:<16} {dt:6.1f}  {first}")
    killed = sum(r.startswith("killed") for _, r, _, _ in rows)
    survived = [m.name for m, r, _, _ in rows if r == "SURVIVED"]
    errors = [m.name for m, r, _, _ in rows if not r.startswith("killed") and r != "SURVIVED"]
    if args.equivalent:
        # the other way round: an "equivalent" mutant that a test kills is not equivalent
        not_equivalent = [m.name for m, r, _, _ in rows if r.startswith("killed")]
        print(f"\nequivalent mutants: {len(survived)}/{len(rows)} survived, as they must"
              + (f"; killed, so not equivalent: {', '.join(not_equivalent)}"
                 if not_equivalent else "")
              + (f"; errors: {', '.join(errors)}" if errors else ""))
    else:
        print(f"\nscore: {killed}/{len(rows)} killed"
              + (f"; survived: {', '.join(survived)}" if survived else "")
              + (f"; errors: {', '.join(errors)}" if errors else ""))
    print(f"time: {t_end - t_start:.0f} s in all (baseline {t_mut - t_start:.0f} s, "
          f"mutants {t_end - t_mut:.0f} s)")
    print("by MODEL.md section and back end:\n" + summary_counts([m for m, *_ in rows]))
    if errors:
        return 2
    return (1 if killed else 0) if args.equivalent else (1 if survived else 0)


if __name__ == "__main__":
    sys.exit(main())
