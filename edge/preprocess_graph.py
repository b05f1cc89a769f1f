"""The preprocessing as an ONNX graph: raw camera frames → frames at model resolution.

One implementation, two users: `Downscaler` runs this graph under onnxruntime to build
datasets, and the export puts the very same nodes in front of every model. So training data
and the car see the same numbers bit for bit, by construction (a test checks it anyway).
`edge.preprocess` holds the definition in numpy, the oracle the graph is tested against.

Why it looks the way it does (measured with onnxruntime on 2 cores, docs/benchmarks.md):
every pass over the 2 MB frame costs more than the filter's arithmetic, and slices, gathers
and transposes along the inner axis cost most. So:

- each horizontal pass reads the camera's interleaved bytes as they are, in a free reshape to
  `chunks` pieces per row, and runs one integer matmul (uint8 × int8, exact in int32) whose
  weights are the filter's taps for one piece: a polyphase filter without im2col. The few
  outputs whose taps differ between pieces (the image borders, where the taps are
  renormalized, and the seams between pieces) come from a second, small matmul over thin
  slices around them. Outputs land out of order; a cheap row gather at model resolution
  puts them back.
- RGB rounds to 8 bits between the passes (as Pillow does), inside `QLinearMatMul`, and runs
  its vertical pass the same way on the transposed, 4× narrower result.
- Depth is a normalized convolution over valid pixels. Its horizontal pass filters the Z16
  frame's two bytes as two channels (`depth_bytes`, the same buffer as `depth` viewed as
  uint8: no full-resolution copy or cast; ONNX has no bitcast, so the caller passes both
  views) and the validity mask (from `depth`, one Cast to bool); the vertical pass is a float
  matmul on integers, exact because every partial sum stays below 2²⁴.

The `area` filter (block means) is the same idea with less to do: a block touches no
neighbour, so each row pass is one matmul of ones over pieces of a few blocks, with no border
or seam outputs and no reordering, and each column pass a `ReduceSum`; RGB is rounded once,
after the column pass, and depth's two bytes are added at model resolution.

Every integer product stays exact on every x86 kernel: where one output column meets two
adjacent bytes of one channel (the RGB vertical pass), taps are at most 64, so a pair of
uint8 × int8 products fits the int16 of AVX2's `vpmaddubsw`; in the interleaved passes
adjacent bytes are different channels and never meet the same column.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from edge.preprocess import (
    ALIGN_NO_DATA,
    ALIGN_SURFACE,
    DEPTH_VALID_WEIGHT,
    FrameSpec,
    IntegerFilter,
    align_points,
    frame_feeds,
    integer_filters,
)

OPSET = 19
PREFIX = "preprocess/"
# The outputs, at model resolution; the exported step takes them as its frames.
RGB_SMALL, DEPTH_SMALL = "rgb_small", "depth_small"
# The camera's map from depth pixels to color pixels, an input where the graph aligns depth.
DEPTH_TO_COLOR = "depth_to_color"


class _Builder:
    def __init__(self):
        self.nodes: list[onnx.NodeProto] = []
        self.initializers: list[onnx.TensorProto] = []
        self._count = 0

    def name(self, hint: str) -> str:
        self._count += 1
        return f"{PREFIX}{hint}_{self._count}"

    def const(self, array, hint: str = "const") -> str:
        name = self.name(hint)
        self.initializers.append(numpy_helper.from_array(np.asarray(array), name))
        return name

    def op(self, op_type: str, inputs: list[str], output: str | None = None, outputs: int = 1, **attrs):
        """One node; its output is named `output` (a graph output) or gets a fresh name."""
        names = [output] if output else [self.name(op_type.lower()) for _ in range(outputs)]
        self.nodes.append(helper.make_node(op_type, inputs, names, name=names[0], **attrs))
        return names[0] if outputs == 1 else names

    def reshape(self, x: str, shape) -> str:
        return self.op("Reshape", [x, self.const(np.array(shape, np.int64), "shape")])

    def transpose(self, x: str, perm) -> str:
        return self.op("Transpose", [x], perm=list(perm))

    def concat(self, parts: list[str], axis: int) -> str:
        return parts[0] if len(parts) == 1 else self.op("Concat", parts, axis=axis)

    def slice(self, x: str, start: int, end: int, axis: int) -> str:
        ints = lambda value: self.const(np.array([value], np.int64), "index")  # noqa: E731
        return self.op("Slice", [x, ints(start), ints(end), ints(axis)])

    def gather_rows(self, x: str, index) -> str:
        if np.array_equal(index, np.arange(len(index))):
            return x
        return self.op("Gather", [x, self.const(np.asarray(index, np.int64), "order")], axis=0)

    def matmul_u8(self, x: str, weights: np.ndarray, scale: int) -> str:
        """uint8 x × int8 weights, rounded to uint8 as round(x·w / scale), half to even."""
        one = self.const(np.float32(1.0), "one")
        return self.op(
            "QLinearMatMul",
            [
                x, one, self.const(np.uint8(0), "zero"),
                self.const(weights.astype(np.int8), "taps"), one, self.const(np.int8(0), "zero"),
                self.const(np.float32(scale), "scale"), self.const(np.uint8(0), "zero"),
            ],
        )  # fmt: skip

    def matmul_i32(self, x: str, weights: np.ndarray) -> str:
        return self.op("MatMulInteger", [x, self.const(weights.astype(np.int8), "taps")])


@dataclass
class _Part:
    """One matmul's output: `name` is [rows, len(order)], column i holds output `order[i]`
    (an index into outputs × channels, output-major)."""

    name: str
    order: np.ndarray
    block: int  # the columns run in blocks of channels × block (channel-major within a block)


def _chunks(outputs: int) -> int:
    """How many equal pieces to cut a pass into: pieces of ~50 outputs ran fastest
    (docs/benchmarks.md); a window spans 6 outputs, so a piece needs at least 12 to keep most."""
    divisors = [n for n in range(1, outputs + 1) if outputs % n == 0 and outputs // n >= 12]
    return min(divisors, key=lambda n: abs(outputs // n - 50)) if divisors else 1


@dataclass
class _Pieces:
    """A pass cut into `chunks` equal pieces: the taps every piece shares (`shared`, for the
    outputs `kept` of each piece) and the outputs whose taps differ (`fixed`: image borders and
    seams), with the runs of input positions those read."""

    chunks: int
    piece_in: int
    piece_out: int
    kept: np.ndarray
    shared: np.ndarray  # [len(kept), piece_in]
    fixed: np.ndarray
    runs: list[np.ndarray]

    @classmethod
    def of(cls, taps: np.ndarray, chunks: int = 0) -> _Pieces:
        outputs, inputs = taps.shape
        chunks = chunks or _chunks(outputs)
        piece_in, piece_out = inputs // chunks, outputs // chunks
        rows = [taps[k * piece_out : (k + 1) * piece_out] for k in range(chunks)]
        local = [row[:, k * piece_in : (k + 1) * piece_in] for k, row in enumerate(rows)]
        # Shared: all of the output's taps inside its own piece, the same in every piece.
        same = np.all(
            [
                (np.abs(rows[k]).sum(1) == np.abs(local[k]).sum(1)) & (local[k] == local[0]).all(1)
                for k in range(chunks)
            ],
            axis=0,
        )
        kept = np.flatnonzero(same)
        fixed = np.array([o for o in range(outputs) if not same[o % piece_out]], np.int64)
        used = np.flatnonzero(np.abs(taps[fixed]).sum(0)) if len(fixed) else np.array([], np.int64)
        runs = np.split(used, np.flatnonzero(np.diff(used) > 1) + 1) if len(used) else []
        return cls(chunks, piece_in, piece_out, kept, local[0][kept], fixed, runs)

    def kept_outputs(self) -> np.ndarray:
        return np.concatenate([k * self.piece_out + self.kept for k in range(self.chunks)])

    def fixed_taps(self, taps: np.ndarray) -> np.ndarray:
        return taps[self.fixed][:, np.concatenate(self.runs)]


def _row_pass(
    b: _Builder,
    x: str,
    rows: int,
    taps: np.ndarray,
    channels: int,
    kind: str,
    scale: int = 1,
    chunks: int = 0,
) -> list[_Part]:
    """The filter along the inner axis of `x` ([rows, inputs × channels], channels
    interleaved, uint8) → parts holding every output × channel; `kind` "u8" rounds by
    `scale`, "i32" keeps the exact sums. `chunks` 0 picks the number of pieces."""
    pieces = _Pieces.of(taps, chunks)
    matmul = (lambda x_, w: b.matmul_u8(x_, w, scale)) if kind == "u8" else b.matmul_i32

    def weights(block: np.ndarray) -> np.ndarray:
        """[outputs', inputs'] taps → [inputs' × channels, channels × outputs'] (channel-major
        columns: channel c of output j is column c·outputs' + j)."""
        n_out, n_in = block.shape
        matrix = np.zeros((n_in, channels, channels, n_out), np.int64)
        for c in range(channels):
            matrix[:, c, c, :] = block.T
        return matrix.reshape(n_in * channels, channels * n_out)

    def column_order(outputs: np.ndarray) -> np.ndarray:
        return (outputs[None, :] * channels + np.arange(channels)[:, None]).ravel()

    parts = []
    if len(pieces.kept):
        cut = b.reshape(x, [rows * pieces.chunks, pieces.piece_in * channels])  # free: a view
        out = b.reshape(matmul(cut, weights(pieces.shared)), [rows, -1])
        order = np.concatenate(
            [column_order(outputs) for outputs in np.split(pieces.kept_outputs(), pieces.chunks)]
        )
        parts.append(_Part(out, order, len(pieces.kept)))
    if len(pieces.fixed):
        slices = [b.slice(x, run[0] * channels, (run[-1] + 1) * channels, axis=1) for run in pieces.runs]
        out = matmul(b.concat(slices, axis=1), weights(pieces.fixed_taps(taps)))
        parts.append(_Part(out, column_order(pieces.fixed), len(pieces.fixed)))
    return parts


def _column_pass_float(b: _Builder, x: str, taps: np.ndarray) -> tuple[str, np.ndarray]:
    """The filter along the rows of float `x` ([inputs, columns], integer-valued) →
    ([outputs, columns] with row i holding output order[i], order): the pieces of
    `_row_pass`, as float matmuls with the taps on the left."""
    pieces = _Pieces.of(taps)
    parts, order = [], []
    if len(pieces.kept):
        cut = b.reshape(x, [pieces.chunks, pieces.piece_in, -1])
        shared = b.const(pieces.shared.astype(np.float32), "taps")
        parts.append(b.reshape(b.op("MatMul", [shared, cut]), [pieces.chunks * len(pieces.kept), -1]))
        order.append(pieces.kept_outputs())
    if len(pieces.fixed):
        rows = b.concat([b.slice(x, run[0], run[-1] + 1, axis=0) for run in pieces.runs], axis=0)
        parts.append(b.op("MatMul", [b.const(pieces.fixed_taps(taps).astype(np.float32), "taps"), rows]))
        order.append(pieces.fixed)
    return b.concat(parts, axis=0), np.concatenate(order)


def _inverse(order: np.ndarray) -> np.ndarray:
    inverse = np.empty_like(order)
    inverse[order] = np.arange(len(order))
    return inverse


def _rgb(b: _Builder, spec: FrameSpec, filters: IntegerFilter, planar: bool) -> str:
    height, width, (h, w) = spec.raw_height, spec.raw_width, (spec.model_height, spec.model_width)
    rows = b.reshape("rgb", [height, width * 3])
    parts = _row_pass(b, rows, height, filters.width, 3, "u8", filters.width_scale)
    # Transposed, the vertical pass is a row pass too (one channel, and 4× narrower).
    columns = b.concat([b.transpose(part.name, [1, 0]) for part in parts], axis=0)
    order = np.concatenate([part.order for part in parts])
    # One piece: its outputs stay in order, and at this size the waste is cheaper than a gather.
    (vertical,) = _row_pass(b, columns, len(order), filters.height, 1, "u8", filters.height_scale, chunks=1)
    rows = _inverse(order).reshape(w, 3)  # the row of each (column, channel)
    if planar:  # [3, h, w]: a transpose of 2-D planes, which onnxruntime does fast
        small = b.transpose(b.reshape(b.gather_rows(vertical.name, rows.T.ravel()), [3, w, h]), [0, 2, 1])
    else:
        small = b.transpose(b.reshape(b.gather_rows(vertical.name, rows.ravel()), [w, 3, h]), [2, 0, 1])
    return b.op("Reshape", [small, b.const(np.array(_rgb_shape(spec, planar), np.int64))], RGB_SMALL)


def _rgb_shape(spec: FrameSpec, planar: bool) -> list[int]:
    h, w = spec.model_height, spec.model_width
    return [1, 3, h, w] if planar else [1, h, w, 3]


def _depth(b: _Builder, spec: FrameSpec, filters: IntegerFilter, output: str) -> str:
    height, width, (h, w) = spec.raw_height, spec.raw_width, (spec.model_height, spec.model_width)
    # Channel 0 of depth_bytes is the low byte, 1 the high byte (Z16 is little-endian); the
    # two are filtered apart, exactly, and added at model resolution.
    parts = _row_pass(b, b.reshape("depth_bytes", [height, width * 2]), height, filters.depth_width, 2, "i32")
    valid = b.op("Cast", [b.op("Cast", ["depth"], to=TensorProto.BOOL)], to=TensorProto.UINT8)
    valid_parts = _row_pass(b, b.reshape(valid, [height, width]), height, filters.depth_width, 1, "i32")
    # Planes low, high, valid, each w wide: where each part's columns land.
    order = [(p.order % 2) * w + p.order // 2 for p in parts] + [2 * w + p.order for p in valid_parts]
    sums = [b.op("Cast", [p.name], to=TensorProto.FLOAT) for p in parts + valid_parts]
    filtered, row_order = _column_pass_float(b, b.concat(sums, axis=1), filters.depth_height)
    filtered = b.transpose(b.gather_rows(filtered, _inverse(row_order)), [1, 0])  # [3·w, h]
    planes = b.reshape(b.gather_rows(filtered, _inverse(np.concatenate(order))), [3, w, h])
    low, high, weight = b.op("Split", [planes, b.const(np.array([1, 1, 1], np.int64))], outputs=3, axis=0)
    total = b.op("Add", [low, b.op("Mul", [high, b.const(np.float32(256.0))])])
    depth = _valid_mean(b, total, weight, filters.depth_valid_weight)
    depth = b.op("Clip", [depth, b.const(np.float32(0.0)), b.const(np.float32(65535.0))])
    return b.op("Cast", [b.transpose(depth, [0, 2, 1])], output, to=TensorProto.UINT16)


def _valid_mean(b: _Builder, total: str, weight: str, least_weight: float) -> str:
    """round(total / weight) where the valid pixels weigh at least `least_weight`, else 0: a
    normalized convolution's depth. Unusable pixels are multiplied by 0 (onnxruntime's `Where`
    with a scalar took 40 µs for 25 K values, four elementwise nodes' worth); Max keeps 0 / 0
    away."""
    mean = b.op("Round", [b.op("Div", [total, b.op("Max", [weight, b.const(np.float32(1.0))])])])
    usable = b.op("GreaterOrEqual", [weight, b.const(np.float32(least_weight))])
    return b.op("Mul", [mean, b.op("Cast", [usable], to=TensorProto.FLOAT)])


def _largest_divisor(n: int, at_most: int) -> int:
    return max(d for d in range(1, max(at_most, 1) + 1) if n % d == 0)


def _box_piece(spec: FrameSpec, channels: int) -> int:
    """Outputs per piece of the box filter's row pass: pieces of ≤ 64 bytes ran fastest (at 4×:
    the validity mask 16 outputs, 9 % faster than 8; RGB and depth bytes alike within noise)."""
    return _largest_divisor(spec.raw_height * spec.model_width, 64 // (spec.downscale * channels))


def _box_sums(b: _Builder, x: str, spec: FrameSpec, channels: int, inner: list[int]) -> str:
    """Block sums of `x` (uint8 [H, W × channels], channels interleaved) as float
    [1, h, *inner], `inner` any split of each block row's w × channels sums (interleaved too).

    Along the rows, pieces of q outputs, each one row of one matmul (uint8 × int8 ones, exact;
    pieces may span rows, as no block does: W is a multiple of the factor); down them, a
    `ReduceSum` over each block's rows, exact as every sum stays below 2²⁴ (it ran 25–30 %
    faster than a batched matmul of ones, docs/benchmarks.md). Shaped by one reshape between
    the two, with no other: each node, even a free reshape, costs a few µs to run."""
    f, q = spec.downscale, _box_piece(spec, channels)
    taps = np.zeros((q * f, channels, q, channels), np.int8)
    for j in range(q):
        for c in range(channels):
            taps[j * f : (j + 1) * f, c, j, c] = 1
    pieces = b.reshape(x, [spec.raw_height * spec.model_width // q, q * f * channels])
    sums = b.op(
        "Cast", [b.matmul_i32(pieces, taps.reshape(q * f * channels, q * channels))], to=TensorProto.FLOAT
    )
    blocks = b.reshape(sums, [1, spec.model_height, f, *inner])
    return b.op("ReduceSum", [blocks, b.const(np.array([2], np.int64), "axis")], keepdims=0)


def _rgb_area(b: _Builder, spec: FrameSpec, planar: bool) -> str:
    w, n = spec.model_width, spec.downscale**2
    sums = _box_sums(b, b.reshape("rgb", [spec.raw_height, spec.raw_width * 3]), spec, 3, [w, 3])
    # Round half up in one node: QuantizeLinear rounds half to even; (sum + 1/4) / n lifts an
    # exact half by 1/(4n) and leaves every other mean on its side of the half (it is at least
    # 1/(2n) away); 1/(4n) is far above float32's error at these magnitudes.
    small = b.op(
        "QuantizeLinear",
        [b.op("Add", [sums, b.const(np.float32(0.25))]), b.const(np.float32(n)), b.const(np.uint8(0))],
        None if planar else RGB_SMALL,
    )  # [1, h, w, 3]
    # Planar by one 4-D transpose: onnxruntime's layout optimizer cancels it against its own
    # channels-last transposes cleanly (a 3-D one before the reshape left the network's input
    # scaling on a [h, w, 1, 3] tensor, where its `Div` took 0.5 ms instead of 0.04).
    return b.op("Transpose", [small], RGB_SMALL, perm=[0, 3, 1, 2]) if planar else small


def _depth_area(b: _Builder, spec: FrameSpec, output: str) -> str:
    height, (h, w) = spec.raw_height, (spec.model_height, spec.model_width)
    # Pixels in pieces of q (the last axis of everything below): low + 256 · high, exact below
    # 2²⁴, is then a small matmul per piece (a matrix-vector product per pixel, or Split +
    # Mul + Add, ran several times slower).
    q = _largest_divisor(w, 8)
    # The Z16 frame's low and high bytes summed apart (exact), and the valid pixels counted.
    sums = _box_sums(b, b.reshape("depth_bytes", [height, spec.raw_width * 2]), spec, 2, [w // q, 2 * q])
    bytes_to_depth = np.kron(np.eye(q, dtype=np.float32), np.array([[1.0], [256.0]], np.float32))
    total = b.op("MatMul", [sums, b.const(bytes_to_depth, "bytes")])  # [1, h, w / q, q]
    valid = b.op("Cast", [b.op("Cast", ["depth"], to=TensorProto.BOOL)], to=TensorProto.UINT8)
    weight = _box_sums(b, b.reshape(valid, [height, spec.raw_width]), spec, 1, [w // q, q])
    depth = _valid_mean(b, total, weight, DEPTH_VALID_WEIGHT * spec.downscale**2)
    return b.op("Cast", [b.reshape(depth, [1, h, w])], output, to=TensorProto.UINT16)


def _align(b: _Builder, depth: str, spec: FrameSpec) -> str:
    """`edge.preprocess.align_depth` of uint16 `depth` [1, h, w], node for node in its order of
    float32 operations: the nearest per cell kept by one ScatterElements (reduction min), the
    cells none landed on from their neighbourhood by a grouped Conv (sums) and MaxPools."""
    h, w = spec.model_height, spec.model_width
    n, f = h * w, lambda value: b.const(np.float32(value))  # noqa: E731
    u, v = align_points(h, w)
    seen = b.reshape(b.op("Cast", [depth], to=TensorProto.FLOAT), [1, n])
    has_data = b.op("GreaterOrEqual", [seen, f(1.0)])
    z = b.op("Where", [has_data, seen, f(65535.0)])
    m0, m1, m2, m3 = b.op("Split", [DEPTH_TO_COLOR, b.const(np.ones(4, np.int64))], outputs=4, axis=1)
    terms = b.op("Add", [b.op("Mul", [m0, b.const(u, "u")]), b.op("Mul", [m1, b.const(v, "v")])])
    abc = b.op("Add", [b.op("Mul", [b.op("Add", [terms, m2]), z]), m3])  # [a b c, pixel]
    a, bb, c = b.op("Split", [abc, b.const(np.ones(3, np.int64))], outputs=3, axis=0)
    at = lambda x: b.op("Round", [b.op("Div", [x, b.op("Max", [c, f(1.0)])])])  # noqa: E731
    col, row = at(a), at(bb)
    hit = b.op("GreaterOrEqual", [c, f(1.0)])
    for x, size in ((col, w), (row, h)):
        inside = b.op("And", [b.op("GreaterOrEqual", [x, f(0.0)]), b.op("LessOrEqual", [x, f(size - 1)])])
        hit = b.op("And", [hit, inside])
    index = b.op("Where", [hit, b.op("Add", [b.op("Mul", [row, f(w)]), col]), f(n)])
    index = b.reshape(b.op("Cast", [index], to=TensorProto.INT64), [-1])
    values = b.reshape(b.op("Where", [has_data, seen, f(ALIGN_NO_DATA)]), [-1])
    far = b.const(np.full(n + 1, np.inf, np.float32), "far")  # the last cell takes every miss
    landed = b.op("ScatterElements", [far, index, values], axis=0, reduction="min")
    landed = b.reshape(b.slice(landed, 0, n, 0), [1, 1, h, w])
    real = b.op("LessOrEqual", [landed, f(65535.0)])
    # Sums of each 3 × 3 neighbourhood's landed depths and their count in one grouped Conv
    # (whole numbers below 2²⁴: exact in any order); the nearest and farthest by MaxPool.
    both = b.concat(
        [b.op("Where", [real, landed, f(0.0)]), b.op("Cast", [real], to=TensorProto.FLOAT)], axis=1
    )
    sums = b.op(
        "Conv", [both, b.const(np.ones((2, 1, 3, 3), np.float32), "ones")], group=2, pads=[1, 1, 1, 1]
    )
    total, count = b.op("Split", [sums, b.const(np.ones(2, np.int64))], outputs=2, axis=1)
    pool = lambda x: b.op("MaxPool", [x], kernel_shape=[3, 3], pads=[1, 1, 1, 1])  # noqa: E731
    nearest = b.op("Neg", [pool(b.op("Neg", [b.op("Where", [real, landed, f(np.inf)])]))])
    farthest = pool(b.op("Where", [real, landed, f(-np.inf)]))
    mean = b.op("Round", [b.op("Div", [total, b.op("Max", [count, f(1.0)])])])
    one_surface = b.op("LessOrEqual", [farthest, b.op("Mul", [nearest, f(ALIGN_SURFACE)])])
    fill = b.op("Where", [one_surface, mean, nearest])
    out = b.op("Where", [b.op("IsInf", [landed]), fill, landed])
    out = b.op("Where", [b.op("Greater", [out, f(65535.0)]), f(0.0), out])
    return b.op("Cast", [b.reshape(out, [1, h, w])], DEPTH_SMALL, to=TensorProto.UINT16)


def build_preprocess_graph(
    spec: FrameSpec, with_depth: bool, opset: int = OPSET, planar: bool = False
) -> onnx.ModelProto:
    """The preprocessing graph: inputs `rgb` uint8 [1, H, W, 3] and, with depth, `depth`
    uint16 [1, H, W] and `depth_bytes` uint8 [1, H, 2W] (the same Z16 frame viewed as bytes;
    `edge.preprocess.frame_feeds` builds both); outputs `rgb_small` uint8 [1, h, w, 3]
    ([1, 3, h, w] when `planar`: the same numbers, as the network takes them) and
    `depth_small` uint16 [1, h, w]."""
    b = _Builder()
    height, width, (h, w) = spec.raw_height, spec.raw_width, (spec.model_height, spec.model_width)
    inputs = [helper.make_tensor_value_info("rgb", TensorProto.UINT8, [1, height, width, 3])]
    outputs = [helper.make_tensor_value_info(RGB_SMALL, TensorProto.UINT8, _rgb_shape(spec, planar))]
    if with_depth:
        inputs.append(helper.make_tensor_value_info("depth", TensorProto.UINT16, [1, height, width]))
        inputs.append(helper.make_tensor_value_info("depth_bytes", TensorProto.UINT8, [1, height, 2 * width]))
        outputs.append(helper.make_tensor_value_info(DEPTH_SMALL, TensorProto.UINT16, [1, h, w]))
    aligns = with_depth and spec.aligns_in_graph
    if aligns and opset < 18:
        raise ValueError(
            f"opset {opset}: aligning depth in the graph needs opset 18 or later (ScatterElements min)"
        )
    if aligns:
        inputs.append(helper.make_tensor_value_info(DEPTH_TO_COLOR, TensorProto.FLOAT, [3, 4]))
    depth = b.name("depth_unaligned") if aligns else DEPTH_SMALL
    if spec.downscale == 1:
        b.op("Transpose", ["rgb"], RGB_SMALL, perm=[0, 3, 1, 2] if planar else [0, 1, 2, 3])
        if with_depth:
            b.op("Identity", ["depth"], depth)
    elif spec.filter == "area":
        _rgb_area(b, spec, planar)
        if with_depth:
            _depth_area(b, spec, depth)
    else:
        filters = integer_filters(spec)
        _rgb(b, spec, filters, planar)
        if with_depth:
            _depth(b, spec, filters, depth)
    if aligns:
        _align(b, depth, spec)
    graph = helper.make_graph(b.nodes, "preprocess", inputs, outputs, b.initializers)
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)])


class Downscaler:
    """`(rgb_small, depth_small) = downscaler(rgb, depth)`: the preprocessing graph under
    onnxruntime, for one frame pair at a time (depth None for RGB-only)."""

    def __init__(self, spec: FrameSpec, with_depth: bool = True, threads: int = 1):
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        model = build_preprocess_graph(spec, with_depth)
        self.session = ort.InferenceSession(
            model.SerializeToString(), options, providers=["CPUExecutionProvider"]
        )
        self.with_depth = with_depth
        self.aligns = with_depth and spec.aligns_in_graph

    def __call__(
        self, rgb: np.ndarray, depth: np.ndarray | None = None, depth_to_color: np.ndarray | None = None
    ):
        """`depth_to_color`: the camera's map (`edge.camera.depth_to_color`) where the spec
        aligns depth at model resolution."""
        if self.with_depth and depth is None:
            raise ValueError("depth: this downscaler was built for RGB-D frames; pass the depth frame")
        if self.aligns and depth_to_color is None:
            raise ValueError(
                "depth_to_color: this frame spec aligns depth at model resolution; pass the camera's map"
            )
        feeds = frame_feeds(
            rgb, depth if self.with_depth else None, None, depth_to_color if self.aligns else None
        )
        outputs = self.session.run(None, feeds)
        return outputs[0][0], (outputs[1][0] if self.with_depth else None)
