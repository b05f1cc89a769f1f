"""Work per step, counted from the ONNX graph itself (so preprocessing counts too):
multiply-accumulates of Conv, DeformConv, MatMul, Gemm and the integer matmuls of the
downscale (MatMulInteger, QLinearMatMul) and the convolutions of an int8 (QDQ) file, which
onnxruntime runs as QLinearConv, element-wise work left out; and the bytes a step must
read at least once (its inputs and the weights)."""

from __future__ import annotations

import math

import onnx
from onnx import shape_inference


def _shapes(model: onnx.ModelProto) -> dict[str, list[int]]:
    inferred = shape_inference.infer_shapes(model)
    shapes = {}
    for value in [*inferred.graph.value_info, *inferred.graph.input, *inferred.graph.output]:
        dims = value.type.tensor_type.shape.dim
        if dims and all(d.HasField("dim_value") for d in dims):
            shapes[value.name] = [d.dim_value for d in dims]
    for initializer in inferred.graph.initializer:
        shapes[initializer.name] = list(initializer.dims)
    return shapes


def count_macs(path) -> dict[str, int]:
    """{"total": all multiply-accumulates, "int8": those of them in integer matmuls}."""
    model = onnx.load(str(path))
    shapes = _shapes(model)
    dequantized = {node.output[0] for node in model.graph.node if node.op_type == "DequantizeLinear"}
    total = integer = 0
    for node in model.graph.node:
        out = shapes.get(node.output[0])
        if out is None:
            continue
        if node.op_type in ("Conv", "DeformConv"):
            weight = shapes[node.input[1]]  # [O, C/group, kh, kw]
            macs = math.prod(out) * math.prod(weight[1:])
            total += macs
            integer += macs if node.op_type == "Conv" and node.input[0] in dequantized else 0
        elif node.op_type in ("MatMul", "MatMulInteger", "QLinearMatMul"):
            macs = math.prod(out) * shapes[node.input[0]][-1]
            total += macs
            integer += macs if node.op_type != "MatMul" else 0
        elif node.op_type == "Gemm":
            a = shapes[node.input[0]]
            transposed = any(attr.name == "transA" and attr.i for attr in node.attribute)
            total += math.prod(out) * (a[0] if transposed else a[-1])
    return {"total": total, "int8": integer}


_BYTES = {onnx.TensorProto.UINT8: 1, onnx.TensorProto.INT8: 1, onnx.TensorProto.UINT16: 2}


def count_bytes(path) -> int:
    """The graph's inputs plus its initializers, in bytes: what one step reads at least once
    (`depth_bytes` is the `depth` frame's own buffer: counted once)."""
    model = onnx.load(str(path))
    total = 0
    for value in model.graph.input:
        if value.name == "depth_bytes":
            continue
        tensor = value.type.tensor_type
        total += math.prod(d.dim_value for d in tensor.shape.dim) * _BYTES.get(tensor.elem_type, 4)
    for initializer in model.graph.initializer:
        total += math.prod(initializer.dims) * _BYTES.get(initializer.data_type, 4)
    return total
