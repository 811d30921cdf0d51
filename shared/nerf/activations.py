"""The field's and the readout's nonlinearities, in the two forms a model can run them.

`EAGER` is PyTorch's own ReLU and ELU: what every model uses unless told otherwise, bit for bit
what fedgrasp has always computed. `FROM_OUTPUTS` computes the same functions with a backward
that reads only the activation's output (ReLU: d/dx = 1 where out > 0; ELU with alpha 1:
d/dx = 1 where out > 0, else out + 1 = exp(x)). It exists for `torch.compile`: given PyTorch's
own ReLU, inductor's partitioner saves the boolean mask `out <= 0` for the backward, and on
this project's CPUs (2.13, AVX-512) the generated kernel that stores a boolean tensor ran at
~20 ns per element, 10x slower than the eager op it replaced (a ReLU + mask over 64,512 x 32
floats: 27 ms compiled against 4 ms eager). Saving the float output instead keeps every stored
tensor a float tensor; the comparison is recomputed inside the fused backward kernel.

The two forms give equal values; their gradients agree exactly for ReLU and to rounding for
ELU (exp(x) against (exp(x) - 1) + 1), which `tests/test_compilation.py` checks.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F


class _ReLUFromOutput(torch.autograd.Function):
    @staticmethod
    def forward(x: torch.Tensor) -> torch.Tensor:
        return torch.relu(x)

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple, output: torch.Tensor) -> None:
        ctx.save_for_backward(output)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        (out,) = ctx.saved_tensors
        return torch.where(out > 0, grad, 0.0)


class _ELUFromOutput(torch.autograd.Function):
    @staticmethod
    def forward(x: torch.Tensor) -> torch.Tensor:
        return F.elu(x)

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple, output: torch.Tensor) -> None:
        ctx.save_for_backward(output)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        (out,) = ctx.saved_tensors
        return grad * torch.where(out > 0, 1.0, out + 1.0)


def relu_from_output(x: torch.Tensor, inplace: bool = False) -> torch.Tensor:
    """ReLU whose backward reads its output (`inplace` is accepted for F.relu's signature and ignored)."""
    return _ReLUFromOutput.apply(x)


def elu_from_output(x: torch.Tensor) -> torch.Tensor:
    """ELU (alpha 1) whose backward reads its output."""
    return _ELUFromOutput.apply(x)


@dataclass(frozen=True)
class Activations:
    relu: Callable[..., torch.Tensor]
    elu: Callable[[torch.Tensor], torch.Tensor]


EAGER = Activations(F.relu, F.elu)
FROM_OUTPUTS = Activations(relu_from_output, elu_from_output)


def use_activations(module: torch.nn.Module, acts: Activations) -> None:
    """Set the nonlinearities of every submodule that declares an `acts` attribute (the field's
    blocks, the readouts)."""
    for m in module.modules():
        if isinstance(getattr(m, "acts", None), Activations):
            setattr(m, "acts", acts)  # noqa: B010 - nn.Module's attribute types do not include dataclasses


@contextlib.contextmanager
def activations_of(module: torch.nn.Module, acts: Activations) -> Iterator[None]:
    """`acts` in every submodule that declares them while the block runs; each one's own after."""
    saved = [(m, m.acts) for m in module.modules() if isinstance(getattr(m, "acts", None), Activations)]
    use_activations(module, acts)
    try:
        yield
    finally:
        for m, own in saved:
            setattr(m, "acts", own)  # noqa: B010
