"""The architecture of one model as plain data: what a checkpoint stores and the builder reads."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from edge.camera import Intrinsics
from edge.errors import EdgeError
from edge.metadata import NORMALIZATIONS  # an exported model states it: the base owns the names

EXTRACTORS = ("rgb", "early", "late", "dcn", "zacn")
CORES = ("lstm", "ltc", "cfc", "lrc")
ARCHITECTURES = tuple(f"{extractor}-{core}" for extractor in EXTRACTORS for core in CORES)
ELASTANCES = ("asymmetric", "symmetric")
# How ZACN gets its offsets (edge.models.zacn): "paper" as its text (metric depth of the whole
# frame, the camera's intrinsics, every window), "authors" as their public code, "aligned" ours
# with depth sampled where the feature map's receptive fields are centred.
ZACN_OFFSETS = ("paper", "authors", "aligned")
WIRING_SEED = 22222  # our NCP wiring seed
AUTHORS_WIRING_SEED = 20240109  # the NCP wiring seed in the authors' public code
# Where the authors' public code differs from the paper's text, as named presets (edge-train
# --fidelity): "paper" follows the text (signed DCN offsets, as deformable convolutions have
# them; our own wiring seed), "authors" their code (ReLU on the DCN offsets, as Table I was
# made; their wiring seed; their ZACN offsets; their padding of padded DCN/ZACN heads). Only
# DCN, ZACN and the NCP cores (LTC, CfC) are affected.
FIDELITY_PRESETS = {
    "paper": {
        "dcn_offset_relu": False,
        "wiring_seed": WIRING_SEED,
        "zacn_offsets": "paper",
        "authors_padding": False,
        "authors_init": False,
        "zscore_unbiased": False,
    },
    "authors": {
        "dcn_offset_relu": True,
        "wiring_seed": AUTHORS_WIRING_SEED,
        "zacn_offsets": "authors",
        "authors_padding": True,
        "authors_init": True,
        "zscore_unbiased": True,
    },
}


class ModelConfigError(EdgeError, ValueError):
    """A model configuration value is not allowed; the message names the key and the choices."""


@dataclass(frozen=True)
class ModelConfig:
    """One of the 20 architectures and its options.

    Frames enter the model as float C × `input_height` × `input_width`: RGB in [0, 1], then (for
    every extractor but `rgb`) depth in metres with 0 meaning "no data".
    """

    architecture: str = "early-lstm"
    normalization: str = "none"
    padded: bool = False
    input_height: int = 120
    input_width: int = 212
    # Camera intrinsics at the camera's own resolution; required by ZACN (geometry offsets).
    intrinsics: Intrinsics | None = None
    # The authors put a ReLU on DCN offsets (offsets ≥ 0 only); signed offsets are the default.
    dcn_offset_relu: bool = False
    # Padded DCN/ZACN as the authors' code pads them (layers 1-3 twice: a 12×24 map at 120×212,
    # Linear(8·12·24)); ours is TF-"same" (15×27). Only with `padded`; other heads agree.
    authors_padding: bool = False
    # The authors' initialization (their BaseModel._initialize_weights): Xavier-uniform weights
    # and bias 0.01 for every Conv2d and Linear (the heads, DCN's offset CNN, the readouts, the
    # CfC/LRC internal linears), Xavier with zero bias for the deformable convolution; otherwise
    # torch's own defaults. Only the starting weights differ: the trained model runs the same.
    authors_init: bool = False
    # z-score with the unbiased std (their `img.std`); ours, tf.image.per_image_standardization's
    # population std. (Their min-max divides without an epsilon: the same numbers, but NaN for
    # a constant image, where ours gives zeros; we keep ours.)
    zscore_unbiased: bool = False
    zacn_offsets: str = "paper"  # ZACN_OFFSETS
    lrc_elastance: str = "asymmetric"
    ltc_ode_unfolds: int = 6
    wiring_seed: int = WIRING_SEED

    def __post_init__(self) -> None:
        if self.architecture not in ARCHITECTURES:
            raise ModelConfigError(
                f"architecture: unknown {self.architecture!r}; choose one of {', '.join(ARCHITECTURES)}"
            )
        _choice("normalization", self.normalization, NORMALIZATIONS)
        _choice("lrc_elastance", self.lrc_elastance, ELASTANCES)
        _choice("zacn_offsets", self.zacn_offsets, ZACN_OFFSETS)
        if self.input_height < 40 or self.input_width < 40:
            raise ModelConfigError(
                f"input size: {self.input_height}x{self.input_width} is too small for the "
                "convolutional head; at least 40x40 is needed"
            )
        if self.ltc_ode_unfolds < 1:
            raise ModelConfigError(f"ltc_ode_unfolds: must be ≥ 1, got {self.ltc_ode_unfolds}")
        if self.extractor == "zacn" and self.intrinsics is None:
            raise ModelConfigError(
                "intrinsics: ZACN computes its offsets from camera geometry and needs the camera "
                "intrinsics (from the camera or the dataset's metadata)"
            )

    @property
    def extractor(self) -> str:
        return self.architecture.split("-")[0]

    @property
    def core(self) -> str:
        return self.architecture.split("-")[1]

    @property
    def in_channels(self) -> int:
        """3 (RGB) for the `rgb` extractor, 4 (RGB + depth) for every other."""
        return 3 if self.extractor == "rgb" else 4

    @property
    def uses_depth(self) -> bool:
        return self.in_channels == 4

    def to_dict(self) -> dict:
        data = asdict(self)
        data["intrinsics"] = self.intrinsics.to_dict() if self.intrinsics else None
        return data

    @classmethod
    def from_dict(cls, data: dict) -> ModelConfig:
        known = {field.name for field in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ModelConfigError(f"unknown model config keys: {', '.join(unknown)}")
        values = dict(data)
        if values.get("intrinsics") is not None:
            values["intrinsics"] = Intrinsics.from_dict(values["intrinsics"])
        return cls(**values)


def _choice(key: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ModelConfigError(f"{key}: unknown {value!r}; choose one of {', '.join(allowed)}")
