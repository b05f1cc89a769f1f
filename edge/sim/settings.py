"""The simulator's settings: the [sim] table of the car's config (edge-run --sim TRACK), which
the car carries unread; they mean something here, and are checked when the simulator starts."""

from __future__ import annotations

from dataclasses import dataclass

from runtime.config import RunConfig, check_choice, check_range, set_setting
from runtime.errors import ConfigError


@dataclass
class SimSettings:
    """The simulated car and track (camera.source = "sim"; needs the `sim` extra)."""

    track: str = "test-hall"  # a shipped layout or a track file
    renderer: str = "gl"  # the camera: gl (OpenGL on EGL, where it opens) or tiny (pybullet's TinyRenderer)
    laps: float = 2.0  # end the run after this many laps (or at a crash)
    actuation_delay_ms: float = 0.0  # model latency injected as actuation delay
    plot: str = ""  # PNG of the trajectory over the track map; empty = none
    # The paper's noise test: Gaussian noise at the model's input (after the downscale; RGB in
    # [0, 1], depth in metres), variance 0.1-0.3 in the paper; see edge.input_noise.
    noise_variance: float = 0.0
    noise_channels: str = "rgbd"  # rgbd (the paper's "RGB-D stream input"), rgb or depth
    noise_clip: bool = True  # clip to the valid range (RGB [0, 1], depth [0, 10 m])
    camera_noise_variance: float = 0.0  # sensor-like noise on the raw 8-bit RGB pixels instead
    delivered_fps: float = 0.0  # frames the car gets per second (e.g. 7 of 30); 0 = every frame
    # The expert beside the model (DAgger, edge.dagger): it labels every frame (what --record
    # writes as the label) and, as a person with the override would, takes over where the car
    # strays this far (m) from the centreline; 0 = no expert.
    expert_takeover_m: float = 0.0


def sim_settings(config: RunConfig) -> SimSettings:
    """The [sim] table of `config` as SimSettings, checked (unknown keys, types, ranges)."""
    sim = SimSettings()
    for key, value in config.sim.items():
        set_setting(sim, f"sim.{key}", value)
    check_choice("sim.renderer", sim.renderer, ("gl", "tiny"))
    check_range("sim.laps", sim.laps, 0.01, 1000.0)
    check_range("sim.actuation_delay_ms", sim.actuation_delay_ms, 0.0, 1000.0)
    check_range("sim.noise_variance", sim.noise_variance, 0.0, 16.0)  # past the paper's 0.3, to failure
    check_range("sim.camera_noise_variance", sim.camera_noise_variance, 0.0, 1.0)
    if sim.noise_channels not in ("rgbd", "rgb", "depth"):
        channels = sim.noise_channels
        raise ConfigError(f"sim.noise_channels: unknown {channels!r}; choose one of rgbd, rgb, depth")
    check_range("sim.delivered_fps", sim.delivered_fps, 0.0, float(config.camera.fps))
    check_range("sim.expert_takeover_m", sim.expert_takeover_m, 0.0, 2.0)
    return sim
