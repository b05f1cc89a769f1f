"""edge-bench's settings: how the loop is run (onnxruntime threads and spinning, int8, the
filter, pinning, depth alignment, the dashboard served), edge-run's own first."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from edge.preprocess import DATASET_FILTER, FrameSpec
from runtime.config import ModelSettings

SPEC = FrameSpec(filter=DATASET_FILTER)  # the car's camera: 848×480, 4× down to 212×120, as new data


def setting_name(threads: int, spinning: bool) -> str:
    return f"{threads} thread{'s' if threads > 1 else ''}, {'spin' if spinning else 'no spin'}"


@dataclass(frozen=True)
class Setting:
    """How the loop runs: onnxruntime threads and spinning, the int8 model, the dashboard
    served with a browser polling it."""

    name: str
    threads: int = ModelSettings.threads
    spinning: bool = False
    int8: bool = False
    dashboard: bool = False
    pinned: bool = False  # onnxruntime's worker on the second core, the loop thread on the first
    aligned: bool = False  # librealsense aligns depth to color in the paced runs, as on the car
    filter: str = SPEC.filter  # the model's antialiasing filter (edge.preprocess.FILTERS)
    align_at: str = SPEC.depth_align_at  # "model": the model's graph aligns depth (ALIGN_AT)
    ort_defaults: bool = False  # onnxruntime's own session options (threads, spinning) instead


# The baseline every model's first setting is set against: the same loop on onnxruntime's
# default session options (its thread count and spinning), like for like.
ORT_DEFAULTS = Setting("onnxruntime's default session options", ort_defaults=True)


EDGE_RUN = Setting(setting_name(ModelSettings.threads, False) + " (edge-run)")  # first unless --setting


# Measured for every RGB-D model beside its first setting: the car's real path without rs.align.
ALIGNED_IN_MODEL = Setting(
    f"{setting_name(ModelSettings.threads, False)}, depth aligned at model resolution", align_at="model"
)


EXPLORE = [
    Setting(setting_name(threads, spinning), threads, spinning)
    for threads in (1, 2)
    for spinning in (False, True)
    if (threads, spinning) != (ModelSettings.threads, False)
] + [
    Setting(f"int8, {setting_name(ModelSettings.threads, False)}", int8=True),
    Setting(f"{setting_name(ModelSettings.threads, False)}, pinned", pinned=True),
    Setting(f"{setting_name(ModelSettings.threads, False)}, depth aligned to color", aligned=True),
    ALIGNED_IN_MODEL,
    Setting(f"{setting_name(ModelSettings.threads, False)}, lanczos filter", filter="lanczos"),
    Setting(f"{setting_name(1, False)}, int8", 1, int8=True),
]


SETTINGS = {setting.name: setting for setting in [EDGE_RUN, *EXPLORE]}


def spec_of(setting: Setting) -> FrameSpec:
    """The frames of the model a setting runs."""
    return dataclasses.replace(SPEC, filter=setting.filter, depth_align_at=setting.align_at)


DASHBOARD = " + dashboard, a browser polling"


def with_dashboard(setting: Setting) -> Setting:
    return dataclasses.replace(setting, name=setting.name + DASHBOARD, dashboard=True)
