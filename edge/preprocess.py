"""Frame preprocessing, torch-free: the one definition of what a model sees.

Raw camera frames (RGB8 and Z16 depth) are downscaled by an integer factor with one of two
antialiasing filters, named by the frame spec's `filter`:

`lanczos` (the paper's; a frame spec that names no filter means it): Pillow's Lanczos-3
(`Image.resize(..., LANCZOS)`: for each output pixel a window of 3·factor input pixels on each
side, clipped at the image border and renormalized), its taps quantized to integers so that
the car computes it exactly (`integer_filters`):

- RGB: the horizontal pass, rounded back to 8 bits, then the vertical pass, rounded to 8 bits;
  each rounding is round(sum / scale), half to even, of exact integer sums.
- Depth: a normalized convolution over valid pixels (0 = no data stays out of the average):
  filtered depth over filtered validity, rounded to the camera's units; 0 where less than half
  of the filter weight saw valid depth.

`area` (what new datasets are built with, `DATASET_FILTER`): the mean of each factor × factor
block (a box filter, OpenCV's INTER_AREA at integer factors). RGB: round(sum / n) half up,
which is Pillow's `Image.reduce(factor)` bit for bit at factors 2, 4 and 8. Depth: the same
normalized mean over the block's valid pixels, 0 where fewer than half are valid. No window
reaches a neighbouring block, so depth edges do not ring and the car's graph does a fraction of
the work: on CPUs without integer matrix units (AVX2-only x86-64, the car's class) the Lanczos
graph costs several times the area graph (docs/benchmarks.md).

`edge.preprocess_graph` builds the ONNX graph that computes this; the dataset builder and the
exported models both run that graph, and `downscale_rgb`/`downscale_depth` here are the
numpy statement of the same arithmetic that the tests hold the graph to, bit for bit.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np

from edge.camera import D435I_HEIGHT, D435I_WIDTH

LANCZOS_LOBES = 3
FILTERS = ("lanczos", "area")
# Where depth is aligned to color: by the camera's driver at camera resolution (librealsense's
# rs.align, before the graph) or by the graph at model resolution (`align_depth`).
ALIGN_AT = ("camera", "model")
# Aligned at model resolution, a depth pixel may span at most this many color cells (its
# centre's neighbourhood fills the rest): the D435i's depth pixels at equal resolution are
# 1.4 color pixels wide; `depth_pixel_span` measures a calibration.
ALIGN_REACH = 2
# The filter `edge-data build` gives a new dataset unless told (and so its models, the bundled
# ones and edge-bench's headline): the one that is fast on every CPU class; FrameSpec's default.
DATASET_FILTER = "area"
# What a frame spec that names no filter was made with: model files, checkpoints and datasets
# from before the area filter existed.
LEGACY_FILTER = "lanczos"
# The area filter's depth mean is exact in float32 up to this factor (docs in `downscale_depth`).
AREA_MAX_DOWNSCALE = 8
# Below this share of filter weight on valid depth, an output depth pixel is "no data".
DEPTH_VALID_WEIGHT = 0.5


def _lanczos(x: np.ndarray) -> np.ndarray:
    x = np.abs(x)
    return np.where(x < LANCZOS_LOBES, np.sinc(x) * np.sinc(x / LANCZOS_LOBES), 0.0)


def lanczos_weights(in_size: int, out_size: int) -> np.ndarray:
    """Resampling matrix [out_size, in_size] (float64): Pillow's Lanczos-3 coefficients."""
    scale = in_size / out_size
    filter_scale = max(scale, 1.0)
    support = LANCZOS_LOBES * filter_scale
    weights = np.zeros((out_size, in_size))
    for i in range(out_size):
        center = (i + 0.5) * scale
        first = max(int(center - support + 0.5), 0)
        last = min(int(center + support + 0.5), in_size)
        taps = _lanczos((np.arange(first, last) - center + 0.5) / filter_scale)
        weights[i, first:last] = taps / taps.sum()
    return weights


@dataclass(frozen=True)
class FrameSpec:
    """What the camera delivers and how it becomes model input."""

    raw_width: int = D435I_WIDTH
    raw_height: int = D435I_HEIGHT
    downscale: int = 4
    depth_units_m: float = 0.001
    depth_aligned_to_color: bool = True
    filter: str = DATASET_FILTER  # the antialiasing filter: one of FILTERS
    depth_align_at: str = "camera"  # one of ALIGN_AT, where depth_aligned_to_color

    def __post_init__(self) -> None:
        if self.filter not in FILTERS:
            raise ValueError(f"filter: must be one of {', '.join(FILTERS)}, got {self.filter!r}")
        if self.depth_align_at not in ALIGN_AT:
            raise ValueError(
                f"depth_align_at: must be one of {', '.join(ALIGN_AT)}, got {self.depth_align_at!r}"
            )
        if self.depth_align_at == "model" and not self.depth_aligned_to_color:
            raise ValueError("depth_align_at: 'model' aligns depth to color; it needs depth_aligned_to_color")
        if self.filter == "area" and self.downscale > AREA_MAX_DOWNSCALE:
            raise ValueError(
                f"filter: area is exact up to downscale {AREA_MAX_DOWNSCALE}, got {self.downscale}; "
                "use lanczos or a smaller factor"
            )
        if self.downscale < 1:
            raise ValueError(f"downscale: must be a whole number ≥ 1, got {self.downscale}")
        if self.raw_width % self.downscale or self.raw_height % self.downscale:
            raise ValueError(
                f"downscale: {self.raw_width}x{self.raw_height} is not divisible by "
                f"{self.downscale}; choose a factor that divides both sides"
            )
        if not self.depth_units_m > 0:
            raise ValueError(f"depth_units_m: must be positive, got {self.depth_units_m}")

    @property
    def aligns_in_graph(self) -> bool:
        """Whether the graph aligns depth (and takes the camera's `depth_to_color` map)."""
        return self.depth_aligned_to_color and self.depth_align_at == "model"

    @property
    def model_width(self) -> int:
        return self.raw_width // self.downscale

    @property
    def model_height(self) -> int:
        return self.raw_height // self.downscale

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> FrameSpec:
        """A frame spec as `to_dict` wrote it; one that names no filter is from before the area
        filter (LEGACY_FILTER)."""
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"frame spec: unknown keys {', '.join(unknown)}")
        return cls(**{"filter": LEGACY_FILTER, **data})


# Exactness bounds. uint8 × int8 products: 127 is the largest int8 tap; where adjacent bytes of
# one channel meet one output (the RGB vertical pass) taps stay ≤ 64, so a pair of products
# fits an int16 (AVX2's vpmaddubsw saturates there). Float passes: integer sums below 2²⁴.
INTERLEAVED_TAP_LIMIT = 127
ADJACENT_TAP_LIMIT = 64
FLOAT_EXACT = 2**24 - 1


@dataclass(frozen=True)
class IntegerFilter:
    """The quantized taps of one frame spec: [outputs, inputs] integer matrices whose rows sum
    to their scale exactly."""

    width: np.ndarray  # RGB horizontal, rows sum to width_scale
    width_scale: int
    height: np.ndarray  # RGB vertical
    height_scale: int
    depth_width: np.ndarray  # depth and validity, horizontal then vertical
    depth_height: np.ndarray
    depth_scale: int  # each depth row sums to it

    @property
    def depth_valid_weight(self) -> float:
        """The filtered-validity threshold in integer units (DEPTH_VALID_WEIGHT of the whole)."""
        return DEPTH_VALID_WEIGHT * self.depth_scale**2


def quantize_taps(weights: np.ndarray, scale: int) -> np.ndarray:
    """round(weights · scale) as int64, each row nudged by ±1 on the taps with the largest
    rounding remainders until it sums to `scale` exactly."""
    exact = weights * scale
    taps = np.rint(exact)
    for row in range(len(taps)):
        missing = int(scale - taps[row].sum())
        if missing:
            candidates = np.flatnonzero(weights[row])
            remainder = (exact[row] - taps[row])[candidates] * np.sign(missing)
            taps[row, candidates[np.argsort(-remainder)[: abs(missing)]]] += np.sign(missing)
    return taps.astype(np.int64)


def _largest_scale(weights: np.ndarray, fits) -> tuple[np.ndarray, int]:
    scale = int(INTERLEAVED_TAP_LIMIT / np.abs(weights).max())
    while not fits(taps := quantize_taps(weights, scale)):
        scale -= 1
    return taps, scale


@lru_cache(maxsize=8)
def integer_filters(spec: FrameSpec) -> IntegerFilter:
    width_weights = lanczos_weights(spec.raw_width, spec.model_width)
    height_weights = lanczos_weights(spec.raw_height, spec.model_height)
    width, width_scale = _largest_scale(width_weights, lambda t: np.abs(t).max() <= INTERLEAVED_TAP_LIMIT)
    height, height_scale = _largest_scale(height_weights, lambda t: np.abs(t).max() <= ADJACENT_TAP_LIMIT)
    # Depth: 255 · Σ|horizontal taps| · Σ|vertical taps| < 2²⁴ keeps the float pass exact;
    # one scale for both passes splits the precision evenly.
    reach = np.abs(width_weights).sum(1).max() * np.abs(height_weights).sum(1).max()
    depth_scale = int(np.sqrt(FLOAT_EXACT / 255 / reach))
    while True:
        depth_width = quantize_taps(width_weights, depth_scale)
        depth_height = quantize_taps(height_weights, depth_scale)
        bound = 255 * np.abs(depth_width).sum(1).max() * np.abs(depth_height).sum(1).max()
        if bound <= FLOAT_EXACT and np.abs(depth_width).max() <= INTERLEAVED_TAP_LIMIT:
            break
        depth_scale -= 1
    for array in (width, height, depth_width, depth_height):
        array.flags.writeable = False
    return IntegerFilter(width, width_scale, height, height_scale, depth_width, depth_height, depth_scale)


def _round_uint8(sums: np.ndarray, scale: int) -> np.ndarray:
    """round(sums / scale) half to even, saturated to 0…255, as the graph's QLinearMatMul does
    it: float32(sum) × float32(1 / scale)."""
    step = np.float32(1.0) / np.float32(scale)
    return np.clip(np.rint(sums.astype(np.float32) * step), 0, 255).astype(np.uint8)


def _block_sums(plane: np.ndarray, spec: FrameSpec) -> np.ndarray:
    """[H, W, …] → int64 [h, w, …]: the sum of each downscale × downscale block."""
    f = spec.downscale
    blocks = plane.reshape(spec.model_height, f, spec.model_width, f, *plane.shape[2:])
    return blocks.astype(np.int64).sum(axis=(1, 3))


def downscale_rgb(rgb: np.ndarray, spec: FrameSpec) -> np.ndarray:
    """uint8 RGB [H, W, 3] → uint8 [h, w, 3]. Lanczos: the horizontal pass first, rounded to 8
    bits, then the vertical (integer sums, computed exactly in float64). Area: each block's
    mean, rounded half up."""
    _check(rgb, np.uint8, 3, "rgb")
    if spec.downscale == 1:
        return rgb.copy()
    if spec.filter == "area":
        n = spec.downscale**2
        return ((2 * _block_sums(rgb, spec) + n) // (2 * n)).astype(np.uint8)
    taps = integer_filters(spec)
    rows = _round_uint8(
        np.einsum("ow,hwc->hoc", taps.width.astype(np.float64), rgb.astype(np.float64)), taps.width_scale
    )
    small = np.einsum("vh,hoc->voc", taps.height.astype(np.float64), rows.astype(np.float64))
    return _round_uint8(small, taps.height_scale)


def downscale_depth(depth: np.ndarray, spec: FrameSpec) -> np.ndarray:
    """uint16 depth [H, W] in camera units (0 = no data) → uint16 [h, w]."""
    _check(depth, np.uint16, 2, "depth")
    if spec.downscale == 1:
        return depth.copy()
    if spec.filter == "area":
        # Sums below 65535 · 8² < 2²⁴ are exact in float32, and the division is correctly
        # rounded, so the graph's float32 Div and Round give these numbers exactly.
        total = _block_sums(depth, spec).astype(np.float32)
        weight = _block_sums(depth > 0, spec).astype(np.float32)
        valid_weight = np.float32(DEPTH_VALID_WEIGHT * spec.downscale**2)
        mean = np.rint(total / np.maximum(weight, np.float32(1.0)))
        return np.where(weight >= valid_weight, mean, np.float32(0.0)).astype(np.uint16)
    taps = integer_filters(spec)
    width, height = taps.depth_width.astype(np.float64), taps.depth_height.astype(np.float64)

    def filtered(plane: np.ndarray) -> np.float32:
        return (height @ (plane.astype(np.float64) @ width.T)).astype(np.float32)  # exact integers

    # The graph filters the frame's two bytes apart and adds them in float32.
    total = filtered(depth & 0xFF) + filtered(depth >> 8) * np.float32(256.0)
    weight = filtered(depth > 0)
    mean = np.rint(total / np.maximum(weight, np.float32(1.0)))
    out = np.where(weight >= np.float32(taps.depth_valid_weight), mean, np.float32(0.0))
    return np.clip(out, 0, 65535).astype(np.uint16)


def align_points(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """The pixel centres of an h × w image: u, v float32 [1, h·w]."""
    v, u = np.meshgrid(np.arange(h, dtype=np.float32), np.arange(w, dtype=np.float32), indexing="ij")
    return u.reshape(1, -1), v.reshape(1, -1)


_LAST_UNIT = np.float32(65535.0)
# What a depth pixel without data leaves where it lands: beyond any depth, below "nothing" (inf).
ALIGN_NO_DATA = np.float32(1e9)
# Neighbouring depths within this ratio are one surface (a cell between them takes their mean).
ALIGN_SURFACE = np.float32(1.05)


def align_depth(depth: np.ndarray, depth_to_color: np.ndarray) -> np.ndarray:
    """uint16 depth [h, w] as the depth camera saw it → uint16 [h, w] in the color camera's
    pixels, both at this resolution; `depth_to_color` is `edge.camera.depth_to_color` of the
    two cameras' intrinsics at this resolution. The values stay the depth camera's, as
    librealsense's rs.align leaves them (its z, the same units).

    Each depth pixel lands on the color cell nearest to where its centre projects; where
    several land on one cell the nearest surface wins (an occluded one stays hidden). A pixel
    without data lands as if it were far (65535 units) and marks its cell "no data" unless a
    surface lands there too. A cell that nothing lands on (a depth pixel is up to ALIGN_REACH
    color cells wide, `depth_pixel_span`, so its square covers cells its centre misses) takes
    the mean of the depths landed in its 3 × 3 neighbourhood where they are one surface
    (within ALIGN_SURFACE of each other), else the nearest of them (an edge: the nearer
    surface's square reaches over); 0 (no data) where none landed near (the shadow a near
    object casts beside itself). This is rs.align at model resolution, with the nearest
    surface kept and each pixel's square approximated by the neighbourhood. Every step is a
    float32 elementwise operation, a min, a max, a sum of whole numbers (exact) or a rounding
    in the graph's order, so the graph gives these numbers exactly
    (`tests/test_preprocess_align.py`)."""
    _check(depth, np.uint16, 2, "depth")
    h, w = depth.shape
    m = np.asarray(depth_to_color, np.float32)
    if m.shape != (3, 4):
        raise ValueError(f"depth_to_color: expected a [3, 4] map, got shape {m.shape}")
    seen = depth.astype(np.float32).reshape(1, -1)
    has_data = seen >= 1
    z = np.where(has_data, seen, _LAST_UNIT)
    u, v = align_points(h, w)
    a, b, c = (((m[:, 0:1] * u + m[:, 1:2] * v) + m[:, 2:3]) * z) + m[:, 3:4]  # [pixel] each
    col, row = np.rint(a / np.maximum(c, np.float32(1.0))), np.rint(b / np.maximum(c, np.float32(1.0)))
    hit = (c >= 1) & (col >= 0) & (col <= np.float32(w - 1)) & (row >= 0) & (row <= np.float32(h - 1))
    index = np.where(hit, row * np.float32(w) + col, np.float32(h * w)).astype(np.int64)
    landed = np.full(h * w + 1, np.inf, np.float32)  # the last cell takes every miss
    np.minimum.at(landed, index, np.where(has_data, seen, ALIGN_NO_DATA)[0])
    landed = landed[:-1].reshape(h, w)
    # The cells nothing landed on, from their 3 × 3 neighbourhood's landed depths: their mean
    # where those agree within ALIGN_SURFACE (one surface), else the nearest (an edge).
    real = landed <= _LAST_UNIT

    def around(x: np.ndarray, outside) -> np.ndarray:  # [9, h, w]: each cell's neighbourhood
        padded = np.pad(x, 1, constant_values=outside)
        return np.stack([padded[i : i + h, j : j + w] for i in range(3) for j in range(3)])

    total = around(np.where(real, landed, np.float32(0.0)), 0).sum(axis=0)  # integers: exact
    count = around(real.astype(np.float32), 0).sum(axis=0)
    nearest = around(np.where(real, landed, np.float32(np.inf)), np.inf).min(axis=0)
    farthest = around(np.where(real, landed, np.float32(-np.inf)), -np.inf).max(axis=0)
    mean = np.rint(total / np.maximum(count, np.float32(1.0)))
    fill = np.where(farthest <= nearest * ALIGN_SURFACE, mean, nearest)
    out = np.where(np.isinf(landed), fill, landed)
    # No data: the mark, or nothing near (inf here; in the graph MaxPool's padding, the
    # largest float).
    return np.where(out > _LAST_UNIT, np.float32(0.0), out).astype(np.uint16)


def depth_pixel_span(depth_to_color: np.ndarray, h: int, w: int) -> float:
    """The most color cells one depth pixel spans, along either axis, anywhere in an h × w
    image (at a far depth, where the translation no longer matters): `align_depth` leaves no
    holes while it is below ALIGN_REACH."""
    m = np.asarray(depth_to_color, np.float64)
    u, v = (p.astype(np.float64) for p in align_points(h, w))
    spans = []
    for du, dv in ((0.5, 0.0), (0.0, 0.5)):
        ends = [(m[:, 0:1] * (u + s * du) + m[:, 1:2] * (v + s * dv)) + m[:, 2:3] for s in (-1, 1)]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = [e[:2] / e[2:] for e in ends]
        spans.append(np.nanmax(np.abs(xy[1] - xy[0])))
    return float(max(spans))


def depth_bytes(depth: np.ndarray) -> np.ndarray:
    """A Z16 depth frame [H, W] as its little-endian bytes [H, 2W] (a view when it can be)."""
    return np.ascontiguousarray(depth, dtype="<u2").view(np.uint8)


def frame_feeds(
    rgb: np.ndarray, depth: np.ndarray | None, inputs=None, depth_to_color: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """The graph inputs for one frame pair, batch of one, without copies: `rgb`, and with
    depth `depth` and `depth_bytes` (the same frame twice: ONNX has no bitcast), and the
    camera's `depth_to_color` map where given. `inputs` (names) keeps only those a graph
    declares, for files exported before `depth_bytes`."""
    feeds = {"rgb": rgb[None]}
    if depth is not None:
        feeds["depth"] = depth[None]
        feeds["depth_bytes"] = depth_bytes(depth)[None]
    if depth_to_color is not None:
        feeds["depth_to_color"] = np.asarray(depth_to_color, np.float32)
    return feeds if inputs is None else {name: value for name, value in feeds.items() if name in inputs}


def model_input(rgb_small: np.ndarray, depth_small: np.ndarray | None, depth_units_m: float) -> np.ndarray:
    """Downscaled uint8 RGB and uint16 depth → float32 [C, h, w]: RGB/255, then depth in metres."""
    channels = [np.moveaxis(rgb_small.astype(np.float32) / 255.0, -1, 0)]
    if depth_small is not None:
        channels.append(depth_small.astype(np.float32)[None] * np.float32(depth_units_m))
    return np.concatenate(channels, axis=0)


def preprocess(
    rgb: np.ndarray, depth: np.ndarray | None, spec: FrameSpec, depth_to_color: np.ndarray | None = None
) -> np.ndarray:
    """Raw frames → the float32 [C, h, w] model input, as the exported graph computes it
    (`depth_to_color` where the spec aligns depth at model resolution)."""
    depth_small = None if depth is None else downscale_depth(depth, spec)
    if depth_small is not None and spec.aligns_in_graph:
        if depth_to_color is None:
            raise ValueError(
                "depth_to_color: this frame spec aligns depth at model resolution; pass the camera's map"
            )
        depth_small = align_depth(depth_small, depth_to_color)
    return model_input(downscale_rgb(rgb, spec), depth_small, spec.depth_units_m)


def _check(array: np.ndarray, dtype: type, dims: int, name: str) -> None:
    if array.dtype != dtype or array.ndim != dims:
        raise ValueError(
            f"{name}: expected a {np.dtype(dtype).name} array with {dims} dimensions, "
            f"got {array.dtype} with shape {array.shape}"
        )
