"""The plain-torch deformable convolution against onnxruntime's own DeformConv kernel."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
import torch.nn.functional as F
from onnx import TensorProto, helper

from edge.models.deform import DeformConv2d, deform_conv2d


def onnxruntime_deform_conv(x, offset, weight, bias, stride, padding):
    """A one-node ONNX graph with the standard DeformConv op, run by onnxruntime."""
    kernel = list(weight.shape[2:])
    node = helper.make_node(
        "DeformConv",
        ["x", "w", "offset", "b"],
        ["y"],
        kernel_shape=kernel,
        strides=[stride] * 2,
        pads=[padding] * 4,
        dilations=[1, 1],
        group=1,
        offset_group=1,
    )
    inputs = [
        helper.make_tensor_value_info(name, TensorProto.FLOAT, list(array.shape))
        for name, array in (("x", x), ("w", weight), ("offset", offset), ("b", bias))
    ]
    out_h = (x.shape[2] + 2 * padding - kernel[0]) // stride + 1
    out_w = (x.shape[3] + 2 * padding - kernel[1]) // stride + 1
    out_shape = [x.shape[0], weight.shape[0], out_h, out_w]
    output = helper.make_tensor_value_info("y", TensorProto.FLOAT, out_shape)
    graph = helper.make_graph([node], "deform", inputs, [output])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 19)])
    onnx.checker.check_model(model)
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    feeds = {"x": x, "w": weight, "offset": offset, "b": bias}
    return session.run(None, {k: v.numpy() for k, v in feeds.items()})[0]


@pytest.mark.parametrize("stride,padding", [(1, 1), (1, 0), (2, 1)])
def test_matches_onnxruntime_with_fractional_negative_and_outside_offsets(stride, padding):
    generator = torch.Generator().manual_seed(stride * 10 + padding)
    x = torch.randn(2, 5, 9, 11, generator=generator)
    weight = torch.randn(4, 5, 3, 3, generator=generator)
    bias = torch.randn(4, generator=generator)
    out_h = (9 + 2 * padding - 3) // stride + 1
    out_w = (11 + 2 * padding - 3) // stride + 1
    # Fractional offsets of up to ±6 px: many samples fall partly or wholly outside the image.
    offset = torch.randn(2, 18, out_h, out_w, generator=generator) * 3
    offset[0, 0] = -7.5  # far outside, above
    offset[1, 1] = 12.25  # far outside, right
    ours = deform_conv2d(x, offset, weight, bias, stride, padding).numpy()
    reference = onnxruntime_deform_conv(x, offset, weight, bias, stride, padding)
    assert ours.shape == reference.shape
    assert np.abs(ours - reference).max() <= 1e-4


def test_zero_offsets_equal_plain_convolution():
    torch.manual_seed(1)
    layer = DeformConv2d(6, 8, kernel_size=3, stride=1, padding=1)
    x = torch.randn(3, 6, 5, 16)
    offset = torch.zeros(3, 18, 5, 16)
    expected = F.conv2d(x, layer.weight, layer.bias, stride=1, padding=1)
    assert torch.allclose(layer(x, offset), expected, atol=1e-5)


def test_integer_offset_shifts_the_sampling_grid():
    # A 1×1 kernel with offset (dy, dx) = (0, 1) reads the right-hand neighbour, zero past the edge.
    x = torch.arange(12.0).view(1, 1, 3, 4)
    weight = torch.ones(1, 1, 1, 1)
    offset = torch.zeros(1, 2, 3, 4)
    offset[:, 1] = 1.0
    out = deform_conv2d(x, offset, weight)
    expected = torch.tensor([[1, 2, 3, 0], [5, 6, 7, 0], [9, 10, 11, 0]], dtype=torch.float32)
    assert torch.allclose(out[0, 0], expected, atol=1e-5)


def test_gradients_flow_to_input_weight_and_offsets():
    torch.manual_seed(2)
    x = torch.randn(1, 2, 6, 7, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(3, 2, 3, 3, dtype=torch.float64, requires_grad=True)
    # Keep offsets away from integers: bilinear sampling has kinks there.
    offset = (torch.rand(1, 18, 4, 5, dtype=torch.float64) * 0.8 + 0.1).requires_grad_()
    assert torch.autograd.gradcheck(
        lambda a, b, c: deform_conv2d(a, c, b), (x, weight, offset), eps=1e-6, atol=1e-5
    )


def test_wrong_offset_shape_is_rejected_with_the_expected_shape():
    with pytest.raises(ValueError, match=r"offset must be \(1, 18, 5, 16\)"):
        deform_conv2d(torch.zeros(1, 4, 5, 16), torch.zeros(1, 18, 3, 14), torch.zeros(2, 4, 3, 3), padding=1)
