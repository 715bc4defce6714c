"""numpy in place of two torch CPU kernels that are slow on the 2-core CPUs measured (tanh and dropout masks),
and a node-axis matmul without the copies torch's own makes.

There torch's float32 tanh took about 10x numpy's, and its Bernoulli sampling (one Mersenne-Twister draw per
element, one thread) about 5x these masks; together they were over a third of a `small` training step, and
replacing them took the step from 1.38x to 1.97x the unoptimised step's windows/s on Zen 4
(docs/experiments.md). Both take CPU float32 and bf16 tensors (bf16 through float32), and fall back to torch
where numpy cannot stand in: other devices and dtypes, and graph capture (ONNX export, torch.compile), which
must see torch's own ops.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional

WORD_VALUES = 1 << 16  # a dropout mask element is one uniform 16-bit word
SEED_BOUND = 1 << 62


def _capturing() -> bool:
    return torch.onnx.is_in_onnx_export() or torch.compiler.is_compiling() or torch.jit.is_tracing()


NUMPY_DTYPES = (torch.float32, torch.bfloat16)  # numpy computes bf16 through float32


def _numpy_can_run(x: torch.Tensor) -> bool:
    return x.device.type == "cpu" and x.dtype in NUMPY_DTYPES and not _capturing()


class _NumpyTanh(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        # numpy has no bf16: a bf16 input is computed in float32 and rounded back, which on the Xeon measured
        # took less than half of torch's own bf16 tanh
        y = torch.from_numpy(np.tanh(x.detach().float().contiguous().numpy())).to(x.dtype)
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (y,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(grad, y)


def tanh(x: torch.Tensor) -> torch.Tensor:
    """torch.tanh, computed by numpy on CPU float32 and bf16 tensors (same values to a few ulp, same gradient)."""
    return _NumpyTanh.apply(x) if _numpy_can_run(x) else torch.tanh(x)


class Dropout(nn.Module):
    """Inverted dropout: zeroes each element with probability `p` (rounded to a multiple of 1/65536) and
    scales the rest by 1 / (1 - p) in training mode; the identity in eval mode, so an exported graph has no
    trace of it. Each CPU mask's seed is drawn from torch's generator, so the torch RNG state that a
    checkpoint holds still fixes the masks of a resumed run. A bf16 input (a graph convolution's output under
    autocast) gets the same mask in bf16."""

    def __init__(self, p: float) -> None:
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout probability must be in [0, 1), got {p}")
        self.dropped_words = round(p * WORD_VALUES)
        self.p = self.dropped_words / WORD_VALUES
        self.threshold = np.int16(self.dropped_words - WORD_VALUES // 2)  # words below it are dropped

    def extra_repr(self) -> str:
        return f"p={self.p:.6f}"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.dropped_words == 0:
            return x
        if not _numpy_can_run(x):
            return functional.dropout(x, self.p, training=True)
        return x * self.mask(x.shape).to(x.dtype)

    def mask(self, shape: torch.Size) -> torch.Tensor:
        """0 or 1 / (1 - p) per element, float32, from a seed that torch's generator draws."""
        count = int(np.prod(shape))
        seed = int(torch.randint(SEED_BOUND, (1,)))
        words = np.random.PCG64(seed).random_raw((count + 3) // 4).view(np.int16)[:count]
        kept = (words >= self.threshold).astype(np.float32)
        kept *= np.float32(1.0 / (1.0 - self.p))
        return torch.from_numpy(kept).view(shape)


def node_matmul(matrix: torch.Tensor, x: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """matrix (M, K) @ x (batch, K, F) [+ bias broadcast to (batch, M, F)] -> (batch, M, F), as one batched mm
    over a broadcast matrix, the bias added by the product itself.

    torch computes a 2-D @ 3-D product as one mm with the batch folded into the columns: it transposes x
    into a copy and the result back into another, and backward copies twice more. Those copies were about
    a fifth of a `small` training step (19%; 12% with this function: docs/experiments.md). The matrix is cast
    before it is broadcast, so autocast casts M x K values, not batch x M x K. A bias goes into `baddbmm`,
    which saves a pass over the result. The result keeps the product's dtype, bf16 under autocast (as
    autocast's own baddbmm would), so the batch norm, tanh and dropout after a graph convolution run in bf16
    too: casting every activation to float32 and back cost 9-13% of a training step on the Xeon with AMX, and
    validation at equal steps did not move beyond seed noise (docs/experiments.md). Graph capture keeps the
    plain ops, which export as one MatMul and one Add.
    """
    if x.device.type != "cpu" or _capturing():
        product = matrix @ x
        return product if bias is None else product + bias
    broadcast = matrix.to(x.dtype).expand(x.shape[0], -1, -1)
    if bias is None:
        return torch.bmm(broadcast, x)
    return torch.baddbmm(bias.to(x.dtype), broadcast, x)
