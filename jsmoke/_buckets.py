"""Footprint classes: particles grouped by the size of their billboard on screen.

A billboard's patch is a square of B x B pixels around its centre, B static. One B for all
would cost N * bound^2 per frame; instead each particle is drawn in the smallest class that
holds its footprint, so the cost is the sum of the classes' areas, and a class is at most
twice the area its particles need. Host side (numpy), once per `prepare`.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def bucket_sizes(bound: int, smallest: int = 8, step: float = np.sqrt(2.0)) -> tuple[int, ...]:
    """Patch sizes of the footprint classes: the splat bound, then steps of 1/step (even
    sizes) down to `smallest`."""
    sizes = [bound]
    while True:
        nxt = 2 * int(round(sizes[-1] / step / 2.0))
        if nxt < smallest or nxt >= sizes[-1]:
            break
        sizes.append(nxt)
    return tuple(sizes)


def assign_buckets(footprints: np.ndarray, bound: int, step: float = np.sqrt(2.0)):
    """footprints [K, N] px for each prepared item -> (buckets ((B, capacity), ...), class
    [K, N] index into buckets). Capacities are the max over items, rounded up to 8; step:
    the ratio of one class's patch size to the next's."""
    sizes = bucket_sizes(bound, step=step)
    cls = np.zeros(footprints.shape, np.int64)
    for k, b in enumerate(sizes):
        cls = np.where(footprints <= b - 2, k, cls)
    counts = np.stack([(cls == k).sum(1) for k in range(len(sizes))], 1).max(0)
    keep = [k for k in range(len(sizes)) if counts[k] > 0]
    remap = np.full(len(sizes), -1)
    remap[keep] = np.arange(len(keep))
    buckets = tuple((sizes[k], int(-(-counts[k] // 8) * 8)) for k in keep)
    return buckets, remap[cls]


def bucketed(pos, radius, fade, cls_row, buckets, eye):
    """One item's particles reordered into its class slots, padded with invisible ones (at
    the eye: view depth 0, culled; fade 0). Returns float32 pos [M, 3], radius [M], fade
    [M] and int32 order [M] (the particle's index in the system, -1 for padding)."""
    idx = []
    for k, (_, cap) in enumerate(buckets):
        members = np.nonzero(cls_row == k)[0]
        idx.append(np.concatenate([members, np.full(cap - len(members), -1)]))
    order = np.concatenate(idx).astype(np.int32)
    take = np.maximum(order, 0)
    pad = order < 0
    pos = np.where(pad[:, None], np.asarray(eye)[None], np.asarray(pos)[take])
    radius = np.where(pad, 1.0, np.asarray(radius)[take])
    fade = np.where(pad, 0.0, np.asarray(fade)[take])
    f = lambda a: jnp.asarray(a, jnp.float32)
    return f(pos), f(radius), f(fade), jnp.asarray(order)
