"""edge-bench's settings: how the loop is run (onnxruntime threads and spinning, int8, the
filter, pinning, depth alignment, the dashboard served), edge-run's own first."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from edge.preprocess import FrameSpec
from runtime.config import ModelSettings

SPEC = FrameSpec()  # the car's camera: 848×480, 4× down to 212×120 with new data's filter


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
    # librealsense aligns depth to color in the paced runs: None as edge-run decides for the model
    # (its metadata), True or False whatever it says (what alignment costs)
    aligned: bool | None = None
    filter: str | None = None  # another antialiasing filter (edge.preprocess.FILTERS); None: the model's
    align_at: str | None = None  # "model": the model's graph aligns depth (ALIGN_AT); None: the model's
    ort_defaults: bool = False  # onnxruntime's own session options (threads, spinning) instead
    # a PM QoS request held while it runs (cores kept out of deep idle): edge-run's, unless None
    cpu_latency_us: int | None = 0 if ModelSettings.hold_cores_awake else None
    fifo_priority: int | None = None  # the loop's thread under SCHED_FIFO at this priority


# The baseline every model's first setting is set against: the same loop on onnxruntime's
# default session options (its thread count and spinning), like for like.
ORT_DEFAULTS = Setting("onnxruntime's default session options", ort_defaults=True)


EDGE_RUN = Setting(setting_name(ModelSettings.threads, False) + " (edge-run)")  # first unless --setting


# Measured for every RGB-D model beside its first setting: the car's real path without rs.align.
ALIGNED_IN_MODEL = Setting(
    f"{setting_name(ModelSettings.threads, False)}, depth aligned at model resolution", align_at="model"
)


_TWO = setting_name(ModelSettings.threads, False)
EXPLORE = [
    Setting(setting_name(threads, spinning), threads, spinning)
    for threads in (1, 2)
    for spinning in (False, True)
    if (threads, spinning) != (ModelSettings.threads, False)
] + [
    Setting(f"int8, {setting_name(ModelSettings.threads, False)}", int8=True),
    Setting(f"{setting_name(ModelSettings.threads, False)}, pinned", pinned=True),
    Setting(f"{_TWO}, depth not aligned (what rs.align costs)", aligned=False),
    Setting(f"{_TWO}, cores free to idle deeply (no PM QoS request)", cpu_latency_us=None),
    Setting(f"{_TWO}, loop thread under SCHED_FIFO", fifo_priority=10),
    ALIGNED_IN_MODEL,
    Setting(f"{setting_name(ModelSettings.threads, False)}, lanczos filter", filter="lanczos"),
    Setting(f"{setting_name(1, False)}, int8", 1, int8=True),
]


SETTINGS = {setting.name: setting for setting in [EDGE_RUN, *EXPLORE]}


def spec_of(setting: Setting, base: FrameSpec = SPEC) -> FrameSpec:
    """The frames of the model a setting runs: `base` (the paper's 848×480, or a shipped file's
    own), with the setting's filter and depth path where it names them."""
    return dataclasses.replace(
        base, filter=setting.filter or base.filter, depth_align_at=setting.align_at or base.depth_align_at
    )


DASHBOARD = " + dashboard, a browser polling"


def with_dashboard(setting: Setting) -> Setting:
    return dataclasses.replace(setting, name=setting.name + DASHBOARD, dashboard=True)
