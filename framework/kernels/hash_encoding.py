"""Instant-NGP hash encoding, forward and backward, as Warp kernels under a torch autograd
Function.

Layout and arithmetic are ``plugins/encoders/hash.py``'s (its torch path is the reference and
the fallback): level ``l`` has ``N_l`` cells per axis; point ``x`` in the unit cube falls in cell
``min(floor(x N_l), N_l - 1)`` with in-cell position ``frac = x N_l - cell``; corner
``c = cx + 2 cy + 4 cz`` weighs ``w_x w_y w_z`` (``frac`` or ``1 - frac`` per axis); a dense
level's vertex ``(i, j, k)`` is row ``offset_l + i + j (N+1) + k (N+1)^2``, a hashed one's
``offset_l + ((i * 1) ^ (j * 2654435761) ^ (k * 805459861) mod 2^32) & (T - 1)``; the output is
level-major, ``out[:, l F + f]``.

Gradients: into the table (atomic adds; what training needs) and into the input points (the
deformer upstream of the encoder is trained through them), both first order only. When the
points need a gradient the forward also writes ``d out / d x`` (``[N, L, 3, F]``, from the
table rows it reads anyway, as tiny-cuda-nn does), so the backward reads no table rows for it.
float32 and float64 (kernels compiled per dtype and features per level; float64 lets
``torch.autograd.gradcheck`` check them).

Threads: the forward runs one thread per point, split over the CPU cores by points. The
backward's table writes collide between points, and CPU "atomics" are plain adds
(``warp_runtime``), so on CPU it is split by *levels* instead (levels own disjoint table rows;
levels interleaved over the workers, so each gets coarse and fine ones): every worker runs all
points on its levels and writes its own partial input gradient, summed afterwards. On CUDA: one
launch, real atomics.
"""

# No `from __future__ import annotations`: Warp evaluates the closure kernels' annotations,
# which name the kernel factory's local types.
import functools
from typing import Any

import torch
from torch.autograd.function import once_differentiable

from framework.core.errors import ConfigError
from framework.kernels.warp_runtime import (MIN_SPLIT, array, warp_device, ensure_loaded,
                                            launch, run_parallel, warp)

wp = warp()
wp.set_module_options({"enable_backward": False})  # the backward is written by hand below

_DTYPES = {torch.float32: wp.float32, torch.float64: wp.float64}
_PRIME_Y = wp.constant(wp.uint32(2654435761))  # HashEncoder's PRIMES (the x prime is 1)
_PRIME_Z = wp.constant(wp.uint32(805459861))


@wp.func
def _cell(u: Any, n: int):
    """Cell index along one axis and the position in it (``HashEncoder.level_indices``); the
    index is clamped to ``[0, n-1]`` so no input can read outside its level."""
    p = u * type(u)(n)
    c = wp.clamp(int(wp.floor(p)), 0, n - 1)
    return c, p - type(u)(c)


@wp.func
def _row(n: int, offset: int, dense: bool, mask: wp.uint32, i: int, j: int, k: int):
    """Table row of vertex ``(i, j, k)`` of a level with ``n`` cells per axis."""
    if dense:
        return offset + i + (n + 1) * j + (n + 1) * (n + 1) * k
    h = wp.uint32(i) ^ (wp.uint32(j) * _PRIME_Y) ^ (wp.uint32(k) * _PRIME_Z)
    return offset + int(h & mask)


@wp.func
def _axis_weight(bit: int, frac: Any):
    return wp.where(bit == 1, frac, type(frac)(1.0) - frac)


@functools.lru_cache(maxsize=None)
def _kernels(nf: int, dtype):
    """Forward and backward kernels for ``nf`` features per level in ``dtype``: a table row is a
    ``vector(nf)``, so a level's features accumulate in registers (a loop over a runtime
    feature count kept them in memory: 2.2x slower). Compiled per (nf, dtype) on first use."""
    vec = wp.types.vector(length=nf, dtype=dtype)

    @wp.kernel(module="unique", enable_backward=False)
    def encode(first: int, x: wp.array2d(dtype=dtype), table: wp.array(dtype=vec),
               res: wp.array(dtype=int), offsets: wp.array(dtype=int), num_dense: int,
               mask: wp.uint32, out: wp.array2d(dtype=vec), need_jac: int,
               jac: wp.array3d(dtype=vec)):
        """``out[i, level]``; with ``need_jac``, also ``d out[i, level] / d x[i, axis]`` into
        ``jac[i, level, axis]`` (from the table rows this pass reads anyway)."""
        i = wp.tid() + first
        for level in range(res.shape[0]):
            n = res[level]
            ix, fx = _cell(x[i, 0], n)
            iy, fy = _cell(x[i, 1], n)
            iz, fz = _cell(x[i, 2], n)
            scale = dtype(n)  # d frac / d x
            acc = vec()
            jx = vec()
            jy = vec()
            jz = vec()
            for c in range(8):
                bx = c & 1
                by = (c >> 1) & 1
                bz = (c >> 2) & 1
                wx = _axis_weight(bx, fx)
                wy = _axis_weight(by, fy)
                wz = _axis_weight(bz, fz)
                row = _row(n, offsets[level], level < num_dense, mask, ix + bx, iy + by, iz + bz)
                t = table[row]
                acc = acc + (wx * wy * wz) * t
                if need_jac != 0:
                    # d w / d frac per axis: +1 for the upper corner, -1 for the lower
                    jx = jx + (dtype(2 * bx - 1) * wy * wz * scale) * t
                    jy = jy + (wx * dtype(2 * by - 1) * wz * scale) * t
                    jz = jz + (wx * wy * dtype(2 * bz - 1) * scale) * t
            out[i, level] = acc
            if need_jac != 0:
                jac[i, level, 0] = jx
                jac[i, level, 1] = jy
                jac[i, level, 2] = jz

    @wp.kernel(module="unique", enable_backward=False)
    def encode_grad(first: int, x: wp.array2d(dtype=dtype), res: wp.array(dtype=int),
                    offsets: wp.array(dtype=int), num_dense: int, mask: wp.uint32,
                    level0: int, level_step: int, grad_out: wp.array2d(dtype=vec),
                    need_table: int, grad_table: wp.array(dtype=vec), need_x: int,
                    jac: wp.array3d(dtype=vec), grad_x: wp.array2d(dtype=dtype)):
        """Levels ``level0, level0 + level_step, ...`` of point ``i``: atomic adds into the
        table gradient, and the input gradient from the forward's Jacobian."""
        i = wp.tid() + first
        gx = dtype(0.0)
        gy = dtype(0.0)
        gz = dtype(0.0)
        for level in range(level0, res.shape[0], level_step):
            g = grad_out[i, level]
            if need_x != 0:
                gx = gx + wp.dot(g, jac[i, level, 0])
                gy = gy + wp.dot(g, jac[i, level, 1])
                gz = gz + wp.dot(g, jac[i, level, 2])
            if need_table != 0:
                n = res[level]
                ix, fx = _cell(x[i, 0], n)
                iy, fy = _cell(x[i, 1], n)
                iz, fz = _cell(x[i, 2], n)
                for c in range(8):
                    bx = c & 1
                    by = (c >> 1) & 1
                    bz = (c >> 2) & 1
                    w = _axis_weight(bx, fx) * _axis_weight(by, fy) * _axis_weight(bz, fz)
                    row = _row(n, offsets[level], level < num_dense, mask, ix + bx, iy + by,
                               iz + bz)
                    wp.atomic_add(grad_table, row, w * g)
        if need_x != 0:
            grad_x[i, 0] = gx
            grad_x[i, 1] = gy
            grad_x[i, 2] = gz

    return encode, encode_grad, vec


class _HashEncode(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, table, res, offsets, num_dense: int, mask: int):
        n, levels, nf = x.shape[0], res.shape[0], table.shape[1]
        encode, _, vec = _kernels(nf, _DTYPES[table.dtype])
        out = x.new_empty(n, levels * nf)
        need_jac = ctx.needs_input_grad[0]  # x needs a gradient (grad mode was on at apply)
        # the input gradient's Jacobian [N, L, 3, F], kept for the backward: 3x the output's
        # memory, where recomputing it there cost as much as the table gradient itself
        jac = x.new_empty((n, levels, 3, nf) if need_jac else (1, 1, 3, nf))
        ctx.layout = (num_dense, mask)
        if n:
            launch(encode, n, [array(x), array(table, vec), array(res), array(offsets),
                               num_dense, wp.uint32(mask), array(out.view(n, levels, nf), vec),
                               int(need_jac), array(jac, vec)], warp_device(x))
        ctx.save_for_backward(x, res, offsets, jac if need_jac else None)
        ctx.table_shape = table.shape
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        x, res, offsets, jac = ctx.saved_tensors
        need_x, need_table = ctx.needs_input_grad[:2]
        n, levels, device = x.shape[0], res.shape[0], warp_device(x)
        nf = ctx.table_shape[1]
        _, encode_grad, vec = _kernels(nf, _DTYPES[x.dtype])
        grad_table = x.new_zeros(ctx.table_shape) if need_table else None
        groups = 1 if device != "cpu" or n < MIN_SPLIT else min(levels, torch.get_num_threads())
        grad_x = x.new_zeros(groups, n, 3) if need_x else None
        if n and (need_x or need_table):
            fixed = [array(x), array(res), array(offsets), ctx.layout[0],
                     wp.uint32(ctx.layout[1])]
            g = array(grad_out.contiguous().view(n, levels, nf), vec)
            gt = array(grad_table if need_table else x.new_zeros(1, nf), vec)
            j = array(jac if need_x else x.new_zeros(1, 1, 3, nf), vec)

            def args(k: int):  # worker k: levels k, k + groups, ...
                gx = array(grad_x[k] if need_x else x.new_zeros(1, 3))
                return [*fixed, k, groups, g, int(need_table), gt, int(need_x), j, gx]

            if device == "cpu":
                ensure_loaded(encode_grad, device)
                run_parallel([lambda k=k: wp.launch(encode_grad, dim=n, inputs=[0, *args(k)],
                                                    device=device) for k in range(groups)])
            else:
                launch(encode_grad, n, args(0), device)
        return (grad_x.sum(0) if need_x else None), grad_table, None, None, None, None


def hash_encode(x: torch.Tensor, table: torch.Tensor, resolutions: torch.Tensor,
                offsets: torch.Tensor, num_dense: int, log2_table_size: int) -> torch.Tensor:
    """Encode points ``x [N, 3]`` (in the unit cube: the encoder clamps) with the hash table
    ``table [rows, F]``: ``[N, L F]``, differentiable in ``x`` and ``table``.

    ``resolutions [L]`` cells per axis and ``offsets [L]`` first table row of each level (int
    tensors on ``x``'s device); the first ``num_dense`` levels are stored densely, the rest hashed
    into ``2^log2_table_size`` rows. ``x`` is computed in ``table``'s dtype (float32/float64).
    """
    if table.dtype not in _DTYPES:
        raise ConfigError(f"hash kernels=warp supports float32/float64 tables, got {table.dtype}; "
                          "use kernels=torch")
    return _HashEncode.apply(x.to(table.dtype).contiguous(), table.contiguous(),
                             resolutions.to(torch.int32).contiguous(),
                             offsets.to(torch.int32).contiguous(), int(num_dense),
                             (1 << int(log2_table_size)) - 1)
