"""The closed-loop study's conditions (what changes in the simulator for each) and what the
paper reports for each model and condition on the real car."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from edge.input_noise import PAPER_VARIANCES
from edge.sim.layouts import TEST_SEEDS

PAPER_DELIVERED_FPS = 23.0  # "about 7 of 30 fps dropped"
DROPS_CURVE_FPS = (25.0, 20.0, 15.0, 10.0)  # with clean (30) and the paper's 23: the drops curve
# The car's own delay, frame to wheels: a D435's color frame reaches the host ~60-70 ms after
# exposure (realsense-ros users' measurements), then the loop; two and three frames at 30 fps.
# Every other condition acts on a frame the instant it is rendered (0 ms).
DELAYS_MS = (66.0, 100.0)

# Out of distribution, declared before the study's seeds were trained: halls Hall.randomized
# cannot draw and layouts of a generator training never used. The file is the declaration; its
# hash is fixed here, and a test fails if the file changes (a new family is drawn instead).
OOD_FAMILY = Path(__file__).with_name("ood_family.json")
OOD_FAMILY_SHA256 = "ee5e43bd637e09826ebaf5a7680a969cac1c2905e929119a17e3003f47f96035"


def ood_family() -> dict:
    """The declared family, checked against its hash."""
    data = OOD_FAMILY.read_bytes()
    if hashlib.sha256(data).hexdigest() != OOD_FAMILY_SHA256:
        raise ValueError(f"{OOD_FAMILY} is not the family declared before training (its sha256 differs)")
    return json.loads(data)


def declared_ood() -> tuple:
    """The family's conditions: each hall on the test layout, each layout in its own hall."""
    family = ood_family()
    return (
        *((hall["name"], ("test-hall", {"hall": hall["hall"]}), {}) for hall in family["halls"]),
        *((layout["name"], layout["track"], {}) for layout in family["layouts"]),
    )


def delays(tracks=("test-hall", *(f"gen-test-{seed}" for seed in TEST_SEEDS))) -> tuple:
    """The car's delay (DELAYS_MS) on the test layout and the unseen layouts."""
    return tuple(
        (f"delay {ms:g} ms" + ("" if track == "test-hall" else f", unseen layout {track[-1]}"), track,
         {"sim.actuation_delay_ms": ms})
        for ms in DELAYS_MS
        for track in tracks
    )  # fmt: skip


def _drops(fps: float) -> tuple:
    return (f"drops ({fps:g} of 30 fps)", "test-hall", {"sim.delivered_fps": fps})


# (name, track, config overrides). Noise is the paper's (edge.input_noise: at the model's input,
# on RGB and depth), clipped to the valid range and, to tell the clipping bias from the noise,
# unclipped; "camera noise" is sensor-like noise on the raw pixels before the downscale. A track
# is a shipped layout, or (layout, changes to its file) for a variant the study writes under
# OUT/tracks/.
CONDITIONS = (
    ("clean", "test-hall", {}),
    *((f"noise {v:g}", "test-hall", {"sim.noise_variance": v}) for v in PAPER_VARIANCES),
    *(
        (f"noise {v:g} unclipped", "test-hall", {"sim.noise_variance": v, "sim.noise_clip": False})
        for v in PAPER_VARIANCES
    ),
    ("camera noise 0.1", "test-hall", {"sim.camera_noise_variance": 0.1}),
    _drops(PAPER_DELIVERED_FPS),
    ("out of distribution", "ood-hall", {}),
    # The paper's other unseen conditions, on the test layout. The renderer has no
    # transparency: a clear wall is one side's pipes gone for a stretch, to the camera as to
    # the depth sensor (a D435 sees through clear glass: Sensors 22(19):7378, 2022).
    ("dark hall", ("test-hall", {"hall": {"ambient": 0.12, "diffuse": 0.12, "exposure": 0.45}}), {}),
    (
        "light beam",
        ("test-hall", {"hall": {"ambient": 0.15, "diffuse": 1.0, "light_direction": [0.9, 0.3, 0.25]}}),
        {},
    ),
    ("carpet", ("test-hall", {"hall": {"floor": "carpet"}}), {}),
    ("transparent wall", ("test-hall", {"openings": [[20.0, 25.0, "left"]]}), {}),
    ("pipes removed", ("test-hall", {"openings": [[8.0, 11.0, "both"], [30.0, 33.0, "both"]]}), {}),
    # Layouts nobody trained on (edge.sim.layouts' test seeds), each in its own hall.
    *((f"unseen layout {seed}", f"gen-test-{seed}", {}) for seed in TEST_SEEDS),
)
DROPS_CURVE = tuple(_drops(fps) for fps in DROPS_CURVE_FPS)


# The paper's own perturbations: its input noise (clipped) and its frame drops.
PAPER_PERTURBATIONS = (*(f"noise {v:g}" for v in PAPER_VARIANCES), _drops(PAPER_DELIVERED_FPS)[0])


def on_unseen_layouts(conditions) -> tuple:
    """The paper's perturbations (noise 0.1/0.2/0.3, 23 of 30 fps) among `conditions` again on
    each unseen layout: the study at the paper's scale, its conditions on test-hall and on three
    layouts nobody trained on. (Clean on each layout is already a condition: `unseen layout N`;
    the unclipped noise and the drops curve stay on test-hall.)"""
    return tuple(
        (f"{name}, unseen layout {seed}", f"gen-test-{seed}", overrides)
        for name, track, overrides in conditions
        if track == "test-hall" and name in PAPER_PERTURBATIONS
        for seed in TEST_SEEDS
    )


def track_file(out: Path, condition: str, track) -> str:
    """What `sim.track` gets for a condition's track: a shipped layout's name as it is, a
    variant written as a track file under `out/tracks/`."""
    if isinstance(track, str):
        return track
    from edge.sim.track import TRACKS

    base, changes = track
    data = json.loads((TRACKS / f"{base}.json").read_text())
    for key, value in changes.items():
        if key == "hall":
            hall = data.get("hall", "paper")
            data["hall"] = {**({"preset": hall} if isinstance(hall, str) else hall), **value}
        else:
            data[key] = value
    data["name"] = f"{base} ({condition})"
    path = out / "tracks" / f"{base}-{slug(condition)}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2) + "\n")
    return str(path)


def slug(text: str) -> str:
    return "-".join("".join(c if c.isalnum() else " " for c in text.lower()).split())


PAPER_PASSED_CLEAN = ("early-lstm", "late-cfc", "zacn-lrc", "dcn-lstm")


def paper_outcome(architecture: str, condition: str) -> str:
    """What the paper reports on the real car for this architecture and condition ("" where it
    reports nothing). Its drives ran at about 23 of 30 fps (so "clean" and the paper's drops are
    one condition there): no RGB model passed; EARLY-LSTM, LATE-CfC, ZACN-LRC and DCN-LSTM did;
    those four were driven with noise: of variance 0.1 only EARLY-LSTM passed, and it kept
    driving at 0.2 and 0.3 (no RGB model was driven with noise: nothing said). The paper does
    not say whether its noise was clipped. It drove one track: nothing for ours."""
    if "unseen layout" in condition:
        return ""
    passed_clean = architecture in PAPER_PASSED_CLEAN
    if condition in ("clean", f"drops ({PAPER_DELIVERED_FPS:g} of 30 fps)"):
        return "paper: passed" if passed_clean else "paper: failed" if architecture.startswith("rgb-") else ""
    if condition.startswith("noise "):  # only the four that passed clean were driven with noise
        if architecture == "early-lstm":
            return "paper: passed"
        if condition.startswith("noise 0.1") and passed_clean:
            return "paper: failed"
    return ""
