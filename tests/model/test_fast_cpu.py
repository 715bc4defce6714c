"""numpy stand-ins for torch CPU kernels: tanh (values and gradient) and dropout (rate, scale, gradient, eval
identity, masks seeded by torch); the node-axis matmul (values, gradients, exported form)."""

from __future__ import annotations

import io

import onnx
import pytest
import torch

from model.fast_cpu import Dropout, node_matmul, tanh


def test_tanh_matches_torch_in_value_and_gradient():
    x = (torch.randn(256, 66, 16) * 3).requires_grad_()
    y = tanh(x)
    assert torch.allclose(y, torch.tanh(x.detach()), atol=3e-7, rtol=0)
    grad = torch.randn_like(y)
    y.backward(grad)
    assert torch.allclose(x.grad, grad * (1 - torch.tanh(x.detach()) ** 2), atol=1e-6, rtol=0)


def test_tanh_of_bf16_is_the_rounded_float32_tanh_with_torchs_gradient():
    x = (torch.randn(64, 66, 16) * 3).bfloat16().requires_grad_()
    y = tanh(x)
    assert y.dtype == torch.bfloat16 and torch.equal(y, torch.tanh(x.detach().float()).bfloat16())
    grad = torch.randn_like(y)
    y.backward(grad)
    assert x.grad.dtype == torch.bfloat16
    assert torch.equal(x.grad, torch.ops.aten.tanh_backward(grad, y.detach()))


def test_tanh_leaves_other_dtypes_to_torch():
    x = torch.randn(8, 4, dtype=torch.float64)
    assert torch.equal(tanh(x), torch.tanh(x))


def test_drops_at_its_rate_and_scales_what_it_keeps():
    dropout = Dropout(0.1).train()
    x = torch.rand(200, 66, 64) + 0.5  # no zeros of its own
    y = dropout(x)
    dropped = (y == 0).double().mean().item()
    assert dropout.p == pytest.approx(0.1, abs=1 / 65536)
    assert abs(dropped - dropout.p) < 5 * (0.1 * 0.9 / x.numel()) ** 0.5  # five standard errors
    kept = y != 0
    assert torch.allclose(y[kept], x[kept] / (1 - dropout.p))


def test_the_mask_follows_torchs_seed_and_differs_between_calls():
    dropout = Dropout(0.3).train()
    x = torch.ones(64, 30, 16)
    torch.manual_seed(7)
    first, second = dropout(x), dropout(x)
    torch.manual_seed(7)
    assert torch.equal(dropout(x), first) and not torch.equal(first, second)


def test_a_bf16_input_gets_the_same_numpy_mask_in_bf16():
    dropout = Dropout(0.3).train()
    x = torch.ones(64, 30, 16)
    torch.manual_seed(7)
    single = dropout(x)
    torch.manual_seed(7)
    half = dropout(x.bfloat16())
    assert half.dtype == torch.bfloat16 and torch.equal(half.float(), single.bfloat16().float())


def test_the_gradient_is_the_mask():
    dropout = Dropout(0.5).train()
    x = torch.ones(8, 15, 16, requires_grad=True)
    y = dropout(x)
    y.sum().backward()
    assert torch.equal(x.grad, y.detach())  # d(x * mask)/dx = mask, and y = mask for x = 1


def test_eval_mode_and_zero_rate_are_the_identity():
    x = torch.randn(4, 66, 8)
    assert Dropout(0.3).eval()(x) is x
    assert Dropout(0.0).train()(x) is x
    with pytest.raises(ValueError, match="dropout probability"):
        Dropout(1.0)


def test_node_matmul_is_the_matmul_in_value_and_gradient():
    matrix = torch.randn(30, 66, requires_grad=True)
    x = torch.randn(16, 66, 64, requires_grad=True)
    y = node_matmul(matrix, x)
    assert torch.allclose(y, matrix @ x, atol=1e-5)
    grad = torch.randn_like(y)
    y.backward(grad)
    assert torch.allclose(matrix.grad, torch.einsum("bmf,bkf->mk", grad, x.detach()), atol=1e-3)
    assert torch.allclose(x.grad, matrix.detach().T @ grad, atol=1e-4)


def test_node_matmul_under_bf16_autocast_casts_the_matrix_once():
    matrix, x = torch.randn(66, 66), torch.randn(8, 66, 64)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = node_matmul(matrix, x)
        expected = matrix @ x
    assert y.dtype == torch.bfloat16 and torch.equal(y, expected)


@pytest.mark.parametrize("bias_shape", [(64,), (30, 1)])
def test_node_matmul_adds_a_bias_in_value_gradient_and_dtype(bias_shape):
    matrix, x = torch.randn(30, 66), torch.randn(8, 66, 64, requires_grad=True)
    bias = torch.randn(*bias_shape, requires_grad=True)
    y = node_matmul(matrix, x, bias)
    assert y.dtype == torch.float32 and torch.allclose(y, matrix @ x.detach() + bias.detach(), atol=1e-5)
    y.sum().backward()
    assert torch.allclose(bias.grad, torch.ones(8, 30, 64).sum(0).sum_to_size(bias_shape), atol=1e-3)
    with torch.autocast("cpu", dtype=torch.bfloat16):  # the product's dtype, as autocast's baddbmm gives
        mixed = node_matmul(matrix, x.detach(), bias.detach())
        expected = matrix @ x.detach() + bias.detach()
    assert mixed.dtype == torch.bfloat16
    assert torch.allclose(mixed.float(), expected, atol=0.05 * expected.abs().max().item())


def test_node_matmul_exports_as_one_matmul():
    class Conv(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.matrix = torch.nn.Parameter(torch.randn(66, 66))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return node_matmul(self.matrix, x)

    buffer = io.BytesIO()
    torch.onnx.export(Conv(), (torch.randn(2, 66, 64),), buffer, dynamo=False)
    assert [n.op_type for n in onnx.load_from_string(buffer.getvalue()).graph.node] == ["MatMul"]
