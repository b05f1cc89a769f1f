"""Multiply-accumulates per step, counted from the ONNX graph itself (so preprocessing counts
too): Conv, DeformConv, MatMul, Gemm and the integer MatMulInteger of the RGB downscale;
element-wise work is left out."""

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
    total = integer = 0
    for node in model.graph.node:
        out = shapes.get(node.output[0])
        if out is None:
            continue
        if node.op_type in ("Conv", "DeformConv"):
            weight = shapes[node.input[1]]  # [O, C/group, kh, kw]
            total += math.prod(out) * math.prod(weight[1:])
        elif node.op_type in ("MatMul", "MatMulInteger"):
            macs = math.prod(out) * shapes[node.input[0]][-1]
            total += macs
            integer += macs if node.op_type == "MatMulInteger" else 0
        elif node.op_type == "Gemm":
            a = shapes[node.input[0]]
            transposed = any(attr.name == "transA" and attr.i for attr in node.attribute)
            total += math.prod(out) * (a[0] if transposed else a[-1])
    return {"total": total, "int8": integer}
