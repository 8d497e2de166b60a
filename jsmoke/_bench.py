"""Speed against accuracy: the benchmark behind `jsmoke bench`.

One-knob-at-a-time sweeps around a base setting (particle count, resolution, shadow-map
size, splat bound, shadow mode, SCAO mode, and the rung of the model ladder: MODEL.md 8,
`jsmoke._ladder`). For each setting: the JAX forward frame from a
prepared scene (what a solver step costs), the forward frame plus the Jacobian's columns
for the five fitted parameters (jax.jacfwd, what LM uses), the smoke pass alone, the GL back
end's frame and smoke pass on the same machine, and the error of the JAX frame against a
high-quality GL reference of the same scene and rung (shadow map 2048, per-pixel shadows;
with opacity shadows 32 layers of 512 texels). Timings are
medians over repeats after warm-up and block_until_ready, compile time apart. Nothing here
is asserted: the numbers are printed, written to CSV and charted.
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ._compare import psnr
from ._params import PARAM_NAMES, Params, perturbed
from ._prepare import measured_bound, prepare
from ._render import render, render_params, smoke_layer
from ._scene import load_scene

# The Jacobian columns timed: the parameters a fit of the default scene solves for, less
# scao_ridge (a Levenberg-Marquardt step costs one forward-mode column per parameter).
JACOBIAN_PARAMS = ("density", "softness", "smoke_ambient", "scao_ambient", "scao_gain")


def median_seconds(fn, repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        jax.block_until_ready(fn())
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


@dataclass
class Row:
    knob: str
    value: str
    width: int
    particles: int
    shadow_map: int
    splat_bound: int
    shadow_mode: str
    scao_mode: str
    rung: str
    device: str
    prepare_s: float          # with the compile of its stages
    compile_forward_s: float
    forward_ms: float
    smoke_ms: float
    compile_jac_s: float
    forward_jac_ms: float
    gl_frame_ms: float | None
    gl_smoke_ms: float | None
    psnr_db: float | None
    mean_abs: float | None


#: The opacity shadow maps of the high-quality reference: the largest layer count and a
#: map 4x the default's side.
HQ_OPACITY = ("smoke.opacity_layers=32", "smoke.opacity_map_size=512")


def scene_for(base_overrides, particles: int, size: int, shadow_map: int, bound_scale: float,
              shadow_mode: str, scao_mode: str, scene_path=None, rung: str | None = None,
              hq: bool = False):
    """The sweep's scene at one setting; `rung` a name of `jsmoke._ladder` (None: the
    scene's own blend and shadows); `hq`: the high-quality reference's opacity maps."""
    if rung is not None:
        from ._ladder import rung_named
        base_overrides = list(base_overrides) + list(rung_named(rung).overrides)
    base = load_scene(scene_path, list(base_overrides))
    slots = base.smoke.grid[0] * base.smoke.grid[1]
    per_slot = max(1, round(particles / slots))
    sized = load_scene(scene_path, list(base_overrides) + [
        f"render.width={size}", f"render.height={size}", f"smoke.per_slot={per_slot}"])
    if base.render.splat_bound == "auto":
        # what "auto" resolves to at this size and count (the base row keeps "auto")
        bound = "auto" if bound_scale == 1.0 else \
            max(8, int(np.ceil(measured_bound(sized) * bound_scale)))
    else:
        bound = max(8, int(np.ceil(base.render.splat_bound * bound_scale * size
                                   / base.render.height)))
    over = list(base_overrides) + [
        f"render.width={size}", f"render.height={size}", f"smoke.per_slot={per_slot}",
        f"render.splat_bound={bound}", f"light.shadow_map_size={shadow_map}",
        f"render.shadow_mode={shadow_mode}", f"render.scao_mode={scao_mode}"]
    if hq and base.smoke.shadows == "opacity":
        over += list(HQ_OPACITY)
    return load_scene(scene_path, over)


def _gl_times(gl, scene, repeats: int):
    gl.render_scene(scene)  # the first draw compiles the shaders
    frame, smoke = [], []
    res = None
    for _ in range(repeats):
        res = gl.render_scene(scene)
        # every pass of the frame, the opacity maps' included
        frame.append(res.frame_seconds())
        smoke.append(res.seconds.get("smoke", 0.0))
    return 1e3 * float(np.median(frame)), 1e3 * float(np.median(smoke)), res


def compile_frame_and_jacobian(p: Params, fr, cfg):
    """The forward frame and its Jacobian over JACOBIAN_PARAMS (jacfwd), compiled apart:
    (fwd(p, fr), seconds to compile it, jac(vec, fr), vec, seconds to compile that)."""
    t = time.perf_counter()
    fwd = jax.jit(render, static_argnames=("cfg",)).lower(p, fr, cfg).compile()
    c_fwd = time.perf_counter() - t

    def jac(vec, fr):
        at = lambda v: p._replace(**dict(zip(JACOBIAN_PARAMS, v)))
        return jax.jacfwd(lambda v: render(at(v), fr, cfg))(vec)

    vec = jnp.stack([getattr(p, k) for k in JACOBIAN_PARAMS])
    t = time.perf_counter()
    jac_c = jax.jit(jac).lower(vec, fr).compile()
    return fwd, c_fwd, jac_c, vec, time.perf_counter() - t


def bench_one(scene, knob: str, value, repeats: int, gl=None, reference=None) -> Row:
    t0 = time.perf_counter()
    prep = prepare(scene)        # once per setting: its time includes compiling its stages
    jax.block_until_ready(prep.frames)
    t_prep = time.perf_counter() - t0
    fr, cfg = prep.frame(0), prep.cfg
    p = Params.from_scene(scene)
    fwd_c, c_fwd, jac_c, vec, c_jac = compile_frame_and_jacobian(p, fr, cfg)
    t_fwd = median_seconds(lambda: fwd_c(p, fr), repeats)
    sm = jax.jit(smoke_layer, static_argnames=("cfg",)).lower(p, fr, cfg).compile()
    t_smoke = median_seconds(lambda: sm(p, fr), repeats)
    t_jac = median_seconds(lambda: jac_c(vec, fr), max(3, repeats // 2))
    gl_frame = gl_smoke = ps = mae = None
    if gl is not None:
        gl_frame, gl_smoke, _ = _gl_times(gl, scene, repeats)
    if reference is not None:
        img = np.asarray(fwd_c(p, fr))
        ps, mae = psnr(img, reference), float(np.mean(np.abs(img - reference)))
    r = scene.render
    return Row(knob, str(value), r.width, scene.smoke.count, scene.light.shadow_map_size,
               cfg.splat_bound, r.shadow_mode, r.scao_mode, rung_label(scene),
               jax.devices()[0].device_kind, t_prep,
               c_fwd, 1e3 * t_fwd, 1e3 * t_smoke, c_jac, 1e3 * t_jac, gl_frame, gl_smoke, ps,
               mae)


def rung_label(scene) -> str:
    """The scene's rung as the ladder names it: "over + opacity + falloff" and the like."""
    parts = [scene.smoke.blend]
    if scene.smoke.shadows == "opacity":
        parts.append("opacity")
    if scene.light.falloff != "none":
        parts.append("falloff")
    if scene.smoke.bounce > 0:
        parts.append("bounce")
    return " + ".join(parts)


#: The rung sweep: each rung of the ladder beside the base's additive one, and wboit.
SWEEP_RUNGS = ("additive + falloff", "over", "wboit", "over + falloff", "over + opacity",
               "wboit + opacity", "over + opacity + falloff")


def sweeps(gpu: bool, quick: bool):
    """(knob, values) around the base; the base is (particles, size, map, bound x1, pixel,
    flat): 16,384 particles at 256^2 on a CPU, 65,536 at 512^2 on a GPU."""
    if gpu:
        base = dict(particles=65536, size=512, shadow_map=512, bound_scale=1.0,
                    shadow_mode="pixel", scao_mode="flat")
        # 1M particles is left out: without the fragment cache every particle's B x B patch
        # is materialised, ~5,000 fragments a particle at 512^2, beyond the card's memory
        # the base's own value of each knob is the base row: not measured twice
        parts = [4096, 16384, 262144]
        sizes = [256, 1024]
        maps = [256, 1024, 2048]
    else:
        base = dict(particles=16384, size=256, shadow_map=512, bound_scale=1.0,
                    shadow_mode="pixel", scao_mode="flat")
        parts = [1024, 4096, 16384, 65536]
        sizes = [128, 256, 512]
        maps = [128, 256, 512, 1024, 2048]
    if quick:   # a check of the whole benchmark: one more value of each knob
        base.update(particles=256, size=64, shadow_map=128)
        return base, [("base", [None]), ("particles", [1024]), ("size", [96]),
                      ("shadow_map", [256]), ("bound_scale", [1.5]),
                      ("shadow_mode", ["center"]), ("scao_mode", ["smooth"]),
                      ("rung", ["over + opacity"])]
    out = [("base", [None])]
    out += [("particles", parts), ("size", sizes), ("shadow_map", maps),
            ("bound_scale", [1.5, 2.0]), ("shadow_mode", ["center"]), ("scao_mode", ["smooth"]),
            ("rung", list(SWEEP_RUNGS))]
    return base, out


# The knobs a quick sweep runs unless told (--knobs runs any, at its quick value): the two
# whose other value recompiles the fewest of the base's programs (a new size, shadow-map
# size, particle count or splat bound compiles the smoke's stages again, or all of them,
# which on a 2-core CPU is most of a cold run), per-particle shadows and smooth SCAO.
QUICK_KNOBS = ("shadow_mode", "scao_mode")


def run_sweep(out_dir: Path, gpu: bool = False, quick: bool = False, repeats: int = 10,
              with_gl: bool = True, log=print, knobs: tuple | None = None):
    """knobs: which sweeps to run, in that order (default all; quick: QUICK_KNOBS); the
    base row always."""
    from .gl import GLRenderer, gl_available

    base, plan = sweeps(gpu, quick)
    if knobs is None and quick:
        knobs = QUICK_KNOBS
    if knobs is not None:
        by_name = dict(plan)
        unknown = [k for k in knobs if k not in by_name]
        if unknown:
            raise ValueError(f"unknown knob(s) {', '.join(unknown)} (known: "
                             f"{', '.join(k for k, _ in plan if k != 'base')})")
        plan = [("base", [None])] + [(k, by_name[k]) for k in knobs if k != "base"]
    gl = GLRenderer() if with_gl and gl_available()[0] else None
    rows = []
    refs: dict = {}
    out_dir.mkdir(parents=True, exist_ok=True)
    tag = "gpu" if gpu else "cpu"
    csv_path = out_dir / f"bench_{tag}.csv"
    try:
        for knob, values in plan:
            for v in values:
                setting = dict(base)
                if knob != "base":
                    setting[knob] = v
                scene = scene_for((), **setting)
                reference = None
                if gl is not None:
                    key = (setting["particles"], setting["size"], setting.get("rung"))
                    if key not in refs:
                        hq = scene_for((), **dict(setting, shadow_map=2048, shadow_mode="pixel",
                                                  bound_scale=1.0), hq=True)
                        refs[key] = gl.render_scene(hq).frames[0]
                    reference = refs[key]
                row = bench_one(scene, knob, v if knob != "base" else "base", repeats, gl,
                                reference)
                rows.append(row)
                log(format_row(row))
                # rewrite the CSV after every setting: a run cut short keeps what it measured
                with open(csv_path, "w", newline="") as f:
                    w = csv.DictWriter(f, fieldnames=list(asdict(rows[0])))
                    w.writeheader()
                    w.writerows(asdict(r) for r in rows)
    finally:
        if gl is not None:
            gl.release()
    chart_time_vs_error(rows, out_dir / f"bench_{tag}.png", tag)
    return rows


def format_row(r: Row) -> str:
    gl = "" if r.gl_frame_ms is None else (f" | GL frame {r.gl_frame_ms:8.2f} ms smoke "
                                            f"{r.gl_smoke_ms:8.2f} ms")
    err = "" if r.psnr_db is None else f" | {r.psnr_db:6.1f} dB, mean abs {r.mean_abs:.2e}"
    return (f"{r.knob:>11}={r.value:<8} {r.width:>4}^2 N={r.particles:<8} map {r.shadow_map:<5}"
            f" B {r.splat_bound:<4} {r.shadow_mode:<6} {r.scao_mode:<6} {r.rung} | forward "
            f"{r.forward_ms:8.2f} ms smoke {r.smoke_ms:8.2f} ms +jac5 {r.forward_jac_ms:9.2f} ms"
            f" (compile {r.compile_forward_s:.1f}/{r.compile_jac_s:.1f} s){gl}{err}")


def pareto(points):
    """Indices of the points (time, error) that no other point beats on both."""
    idx = []
    for i, (t, e) in enumerate(points):
        if not any((t2 <= t and e2 <= e) and (t2 < t or e2 < e) for t2, e2 in points):
            idx.append(i)
    return sorted(idx, key=lambda i: points[i][0])


def chart_time_vs_error(rows, path: Path, tag: str):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = [(r.forward_ms, r.mean_abs) for r in rows if r.mean_abs is not None]
    if not pts:
        return
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for r in rows:
        if r.mean_abs is None:
            continue
        ax.scatter(r.forward_ms, r.mean_abs, s=25)
        ax.annotate(f"{r.knob}={r.value}", (r.forward_ms, r.mean_abs), fontsize=6,
                    xytext=(3, 3), textcoords="offset points")
    front = pareto(pts)
    ax.plot([pts[i][0] for i in front], [pts[i][1] for i in front], "k--", lw=1,
            label="Pareto front")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("JAX forward frame (ms, median)")
    ax.set_ylabel("mean |JAX - GL reference| (linear RGB)")
    ax.set_title(f"speed against accuracy ({tag}: {rows[0].device})")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run_solvers(out_dir: Path, scene_path=None, overrides=(), starts: int = 3, log=print,
                tag: str = "cpu"):
    """Fit time against recovered-parameter error, per solver (JAX targets, starts x1.5
    and random +-50%)."""
    from ._fit import SOLVERS, fit

    scene = load_scene(scene_path, list(overrides))
    prep = prepare(scene)
    truth = {k: getattr(scene.params, k) for k in PARAM_NAMES}
    targets = render_params(prep, truth)
    rng = np.random.default_rng(0)
    rows = []
    # the parameters this scene draws (the bounce gain only with [smoke] bounce); the first
    # six are perturbed, the lit gain starts at its truth, as before there was a bounce gain
    names = tuple(n for n in PARAM_NAMES if n != "bounce_gain" or prep.cfg.bounce_px > 0)
    for solver in SOLVERS:
        for s in range(starts):
            factors = [1.5] * 6 if s == 0 else list(1.0 + rng.uniform(-0.5, 0.5, 6))
            init = perturbed(truth, names, factors)
            res = fit(prep, targets, names, init, truth, solver=solver, max_steps=200)
            rows.append(dict(solver=solver, start=s, converged=res.converged,
                             steps=res.num_steps, seconds_solve=res.seconds_solve,
                             seconds_compile=res.seconds_compile,
                             max_relative_error=res.max_relative_error))
            log(json.dumps(rows[-1]))
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / f"solvers_{tag}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    for solver in SOLVERS:
        rs = [r for r in rows if r["solver"] == solver]
        ax.scatter([r["seconds_solve"] for r in rs],
                   [max(r["max_relative_error"], 1e-9) for r in rs], label=solver)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("fit time after compile (s)")
    ax.set_ylabel("max relative parameter error")
    ax.set_title(f"fit time against recovered-parameter error ({tag})")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_dir / f"solvers_{tag}.png", dpi=120)
    plt.close(fig)
    return rows


def bench_raster(size: int = 512, shadow_map: int = 512, repeats: int = 10,
                 layout=None) -> dict:
    """Camera G-buffer plus shadow map of a ~10,000-triangle mesh (icosphere, 10,240 faces),
    with the execution layout `prepare` would use (default: this device's)."""
    import trimesh

    from ._camera import make_view
    from ._frame import resolve_layout
    from ._raster import rasterize, tile_counts
    from ._raster import shadow_map as raster_shadow_map

    lay = resolve_layout() if layout is None else layout
    m = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    a = np.asarray(m.vertices)[np.asarray(m.faces)]
    tris = jnp.asarray(np.concatenate([a + [-0.6, 0, 0], a * 0.6 + [0.9, 0.2, 0.3]]),
                       jnp.float32)
    cam = make_view((0, 0.5, 4.5), (0, 0, 0), (0, 1, 0), 45.0, 1.0, 0.1, 20.0)
    light = make_view((3, 4, 3), (0, 0, 0), (0, 1, 0), 60.0, 1.0, 0.5, 20.0)
    tile, chunk = lay.raster_tile, lay.raster_chunk
    kc = lay.tile_budget(tile_counts(cam, tris, size, size, tile=tile))
    kl = lay.tile_budget(tile_counts(light, tris, shadow_map, shadow_map, bottom_up=True,
                                     tile=tile))

    def both(tris):
        g = rasterize(cam, tris, size, size, max_per_tile=kc, tile=tile, chunk=chunk)
        s = raster_shadow_map(light, tris, shadow_map, max_per_tile=kl, tile=tile, chunk=chunk)
        return g.depth, s

    t = time.perf_counter()
    c = jax.jit(both).lower(tris).compile()
    comp = time.perf_counter() - t
    ms = 1e3 * median_seconds(lambda: c(tris), repeats)
    return dict(faces=int(tris.shape[0]), size=size, shadow_map=shadow_map, tile=tile,
                pairs=kc.pairs is not None, compile_s=comp,
                gbuffer_and_shadow_ms=ms, device=jax.devices()[0].device_kind)


def bench_raster_scene(scene, repeats: int = 10) -> dict:
    """Camera G-buffer plus shadow map of a scene's own meshes at its own sizes (`bench_raster`
    on a small setting), called as `prepare` calls them (`_prepare.gbuffers`, `shadow_maps`),
    so that `prepare` of the same scene compiles neither again. compile_s: the first call
    less a steady one."""
    from ._frame import render_config, resolve_layout
    from ._mesh import load_meshes
    from ._raster import rasterize_jit, shadow_map_jit, tile_counts
    from ._setup import camera_view, light_position, light_view

    r = scene.render
    mesh = load_meshes(scene.meshes, r.scao_mode, scene.path)
    lay = render_config(scene, mesh, resolve_layout()).layout
    tris = jnp.asarray(mesh.triangles)
    occ = jnp.asarray(mesh.triangles[mesh.casts_shadow])
    cam = camera_view(scene, 0)
    light = light_view(scene, light_position(scene, 0))
    size = scene.light.shadow_map_size
    kc = lay.tile_budget(tile_counts(cam, tris, r.width, r.height, tile=lay.raster_tile))
    kl = lay.tile_budget(tile_counts(light, occ, size, size, bottom_up=True,
                                     tile=lay.raster_tile))

    def both():
        g = rasterize_jit(cam, tris, width=r.width, height=r.height, max_per_tile=kc,
                          tile=lay.raster_tile, chunk=lay.raster_chunk)
        return g.depth, shadow_map_jit(light, occ, size, max_per_tile=kl, tile=lay.raster_tile,
                                       chunk=lay.raster_chunk)

    t = time.perf_counter()
    jax.block_until_ready(both())
    first = time.perf_counter() - t
    sec = median_seconds(both, repeats)
    return dict(faces=int(tris.shape[0]), size=r.width, shadow_map=size, tile=lay.raster_tile,
                pairs=kc.pairs is not None, compile_s=max(first - sec, 0.0),
                gbuffer_and_shadow_ms=1e3 * sec, device=jax.devices()[0].device_kind)


def fit_seconds(scene_path=None, overrides=(), scene=None) -> dict:
    """One LM fit from x1.5 on JAX targets of the parameters `jsmoke fit` fits by default
    (the six of the additive default scene): compile and solve seconds. scene: a Scene
    instead of scene_path and overrides."""
    from ._fit import default_names, fit

    scene = load_scene(scene_path, list(overrides)) if scene is None else scene
    prep = prepare(scene)
    truth = {k: getattr(scene.params, k) for k in PARAM_NAMES}
    targets = render_params(prep, truth)
    names = default_names(prep.cfg)
    init = perturbed(truth, names, [1.5] * len(names))
    res = fit(prep, targets, names, init, truth)
    res2 = fit(prep, targets, names, init, truth)   # warm: the solve alone
    return dict(steps=res.num_steps, seconds_compile=res.seconds_compile,
                seconds_solve=res2.seconds_solve, max_relative_error=res.max_relative_error)
