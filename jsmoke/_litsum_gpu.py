"""The cached lit sum as one GPU kernel (Pallas, Triton back end).

XLA runs `_fragcache`'s lit sum as several passes over the ~1e8 fragments of a dense frame
(the 4 sigmoids, run sums inside chunks, a scatter), several times the time it takes to
read the cache once (docs/bench/HISTORY.md has the figures). This kernel reads each
fragment once and writes only per-run partial sums:

  for a block of BLOCK fragments (sorted by pixel, so a pixel's fragments are consecutive):
    val_j  = sum_i w_ij sigma(m_ij / s)                    (and d val_j / d s, for a JVP)
    c_j    = prefix sum of val over the block (in registers)
    at the last fragment e_k of each run k of equal pixel p_k in the block:
      out[p_k]     += c_{e_k}
      out[p_{k+1}] -= c_{e_k}         (p_{k+1}: the next run's pixel, inside the block)

which telescopes to out[p_k] += c_{e_k} - c_{e_{k-1}}, the run's sum: two atomic adds per
run instead of one per fragment. A pixel under the smoke's core has ~2,000 fragments, so
most blocks hold one or two runs and the atomics are few and rarely contended.

Shapes: weight, margin [C, 4] float32 (C a multiple of BLOCK), index [C] int32 sorted,
H*W for padding; outputs [H*W] float32. The prefix sum differs from a sequential sum by
rounding only (relative ~1e-7 of the block's total); the CPU path is `_fragcache._scatter`,
and `interpret=True` runs this kernel there for the tests.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

BLOCK = 1024


def run_emitter(idx_ref, start, block: int, count: int, hw: int, interpret: bool = False):
    """emit(ref, v): add the per-run sums of the block's values v [block] (fragments
    start .. start + block of the pixel-sorted idx_ref [count]) into ref [hw], two atomic
    adds per run (the telescoping of the module docstring). For use inside a kernel."""
    lane = lax.broadcasted_iota(jnp.int32, (block,), 0)
    idx = idx_ref[pl.ds(start, block)]
    nxt = plgpu.load(idx_ref.at[pl.ds(start + 1, block)], mask=start + 1 + lane < count,
                     other=hw)
    last = lane == block - 1
    end = (idx != nxt) | last
    plus = end & (idx < hw)
    minus = end & jnp.logical_not(last) & (nxt < hw)
    # masked-off lanes point past the image (never touched), not at a shared dummy pixel
    at_plus = jnp.where(plus, idx, hw + lane)
    at_minus = jnp.where(minus, nxt, hw + lane)

    def emit(ref, v):
        c = jnp.cumsum(v)
        if interpret:  # the interpreter has no masked atomics; it drops out-of-range lanes
            plgpu.atomic_add(ref, (at_plus,), jnp.where(plus, c, 0.0))
            plgpu.atomic_add(ref, (at_minus,), jnp.where(minus, -c, 0.0))
        else:
            plgpu.atomic_add(ref, (at_plus,), c, mask=plus)
            plgpu.atomic_add(ref, (at_minus,), -c, mask=minus)

    return emit


def _kernel(scal_ref, w_ref, m_ref, idx_ref, *refs, hw: int, count: int, block: int,
            deriv: bool, interpret: bool):
    outs = refs[len(refs) // 2:]          # the inputs aliased to them come first
    start = pl.program_id(0) * block
    s = scal_ref[0]                       # softness, clamped at the floor
    dfac = scal_ref[1]                    # 1 / s^2 above the floor, else 0
    w = w_ref[pl.ds(start, block), :]
    m = m_ref[pl.ds(start, block), :]
    emit = run_emitter(idx_ref, start, block, count, hw, interpret)
    sig = 1.0 / (1.0 + jnp.exp(-m / s))
    emit(outs[0], jnp.sum(w * sig, axis=1))
    if deriv:  # d sigma(m / s) / ds = -sigma (1 - sigma) m / s^2
        emit(outs[1], jnp.sum(w * (-sig * (1.0 - sig) * m * dfac), axis=1))


@partial(jax.jit, static_argnames=("hw", "deriv", "interpret"))
def lit_sums(softness, floor, weight, margin, index, hw: int, deriv: bool = False,
             interpret: bool = False):
    """(sum over fragments of w . sigma(m / s) per pixel [H*W],) and with deriv=True also its
    derivative with respect to softness [H*W]; s = max(softness, floor)."""
    count = weight.shape[0]
    if count % BLOCK:
        raise ValueError(f"fragment count {count} is not a multiple of {BLOCK}")
    s = jnp.maximum(softness, floor).astype(jnp.float32)
    dfac = jnp.where(softness > floor, 1.0 / (s * s), 0.0).astype(jnp.float32)
    n_out = 2 if deriv else 1
    zeros = jnp.zeros((hw,), jnp.float32)
    call = pl.pallas_call(
        partial(_kernel, hw=hw, count=count, block=BLOCK, deriv=deriv, interpret=interpret),
        out_shape=[jax.ShapeDtypeStruct((hw,), jnp.float32)] * n_out,
        grid=(count // BLOCK,),
        input_output_aliases={4 + k: k for k in range(n_out)},
        interpret=interpret,
        compiler_params=None if interpret else plgpu.CompilerParams(num_warps=8,
                                                                    num_stages=1),
        name="jsmoke_lit_sum",
    )
    return tuple(call(jnp.stack([s, dfac]), weight, margin, index, *([zeros] * n_out)))
