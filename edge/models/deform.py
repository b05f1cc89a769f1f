"""Deformable convolution in plain torch, exported as the standard ONNX `DeformConv` op.

Semantics are those of `torchvision.ops.deform_conv2d` (one offset group, no mask): the offset
tensor is [B, 2·kh·kw, Ho, Wo] holding (dy, dx) pairs in row-major kernel order, sampling is
bilinear and reads zero outside the image. Torchvision is not a dependency (its PyPI wheels do
not import beside the pinned CPU torch), so the op is written here with `grid_sample`, which is
differentiable in both the input and the sampling positions.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def deform_conv2d(
    x: torch.Tensor,
    offset: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None = None,
    stride: int = 1,
    padding: int = 0,
    dilation: int = 1,
) -> torch.Tensor:
    """x [B, C, H, W], offset [B, 2·kh·kw, Ho, Wo], weight [O, C, kh, kw] → [B, O, Ho, Wo]."""
    batch, channels, height, width = x.shape
    out_channels, _, kernel_h, kernel_w = weight.shape
    out_h = (height + 2 * padding - dilation * (kernel_h - 1) - 1) // stride + 1
    out_w = (width + 2 * padding - dilation * (kernel_w - 1) - 1) // stride + 1
    kernel_points = kernel_h * kernel_w
    if offset.shape != (batch, 2 * kernel_points, out_h, out_w):
        raise ValueError(
            f"deform_conv2d: offset must be {(batch, 2 * kernel_points, out_h, out_w)}, "
            f"got {tuple(offset.shape)}"
        )
    dtype, device = x.dtype, x.device
    # Regular sampling grid: y = i·stride − padding + ki·dilation (same for x), [K, Ho, Wo].
    rows = torch.arange(out_h, dtype=dtype, device=device) * stride - padding
    cols = torch.arange(out_w, dtype=dtype, device=device) * stride - padding
    kernel_rows = torch.arange(kernel_h, dtype=dtype, device=device) * dilation
    kernel_cols = torch.arange(kernel_w, dtype=dtype, device=device) * dilation
    base_y = (kernel_rows.view(-1, 1, 1, 1) + rows.view(1, 1, -1, 1)).expand(kernel_h, kernel_w, out_h, out_w)
    base_x = (kernel_cols.view(1, -1, 1, 1) + cols.view(1, 1, 1, -1)).expand(kernel_h, kernel_w, out_h, out_w)
    offset = offset.view(batch, kernel_points, 2, out_h, out_w)
    sample_y = base_y.reshape(1, kernel_points, out_h, out_w) + offset[:, :, 0]
    sample_x = base_x.reshape(1, kernel_points, out_h, out_w) + offset[:, :, 1]
    # grid_sample with align_corners=False puts pixel i's centre at (2i + 1)/size − 1; zero
    # padding then gives exactly torchvision's "corners outside the image read as zero".
    grid = torch.stack(((2 * sample_x + 1) / width - 1, (2 * sample_y + 1) / height - 1), dim=-1).view(
        batch, kernel_points * out_h, out_w, 2
    )
    sampled = F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    columns = sampled.view(batch, channels * kernel_points, out_h * out_w)
    out = torch.matmul(weight.reshape(out_channels, channels * kernel_points), columns)
    out = out.view(batch, out_channels, out_h, out_w)
    if bias is not None:
        out = out + bias.view(1, -1, 1, 1)
    return out


class _DeformConvOnnx(torch.autograd.Function):
    """Only used while exporting: records one `DeformConv` node.

    Its forward returns zeros of the output shape: when the real computation runs inside the
    traced Function, the TorchScript exporter fails ("Argument passed to at() was not in the
    map"), and the trace needs only the shape. The export's parity check compares the ONNX
    file with the eager model, so the values are checked there.
    """

    @staticmethod
    def forward(ctx, x, weight, offset, bias, stride, padding, dilation):  # noqa: ARG004
        return x.new_zeros(x.shape[0], weight.shape[0], offset.shape[2], offset.shape[3])

    @staticmethod
    def symbolic(g, x, weight, offset, bias, stride, padding, dilation):
        kernel_h, kernel_w = weight.type().sizes()[2:]
        return g.op(
            "DeformConv",
            x,
            weight,
            offset,
            bias,
            kernel_shape_i=[kernel_h, kernel_w],
            pads_i=[padding] * 4,
            strides_i=[stride, stride],
            dilations_i=[dilation, dilation],
            group_i=1,
            offset_group_i=1,
        )


class DeformConv2d(nn.Module):
    """A deformable convolution layer; `forward(x, offset)` with the offset layout above."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        stride: int = 1,
        padding: int = 0,
        dilation: int = 1,
    ):
        super().__init__()
        reference = nn.Conv2d(in_channels, out_channels, kernel_size, stride, padding, dilation)
        self.weight = nn.Parameter(reference.weight.detach().clone())
        self.bias = nn.Parameter(reference.bias.detach().clone())
        self.stride, self.padding, self.dilation = stride, padding, dilation

    def forward(self, x: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
        if torch.onnx.is_in_onnx_export():
            return _DeformConvOnnx.apply(
                x, self.weight, offset, self.bias, self.stride, self.padding, self.dilation
            )
        return deform_conv2d(x, offset, self.weight, self.bias, self.stride, self.padding, self.dilation)

    def extra_repr(self) -> str:
        out_channels, in_channels, kernel, _ = self.weight.shape
        return (
            f"{in_channels}, {out_channels}, kernel_size={kernel}, stride={self.stride}, "
            f"padding={self.padding}"
        )
