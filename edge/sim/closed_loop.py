"""Closed-loop driving in the simulator through the car's own session: `edge-run --sim TRACK`
(this module is edge-run's "sim" rig, found by entry point), and `drive()` for the study and
DAgger (`sim.expert_takeover_m`: the expert labels what the model drives into and takes over).

The simulator builds its parts, the simulated camera and the virtual VESC on a pseudo-terminal,
and hands them to `runtime.session.run_session`, the same session the car runs.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import tempfile
from dataclasses import dataclass
from pathlib import Path

from edge.input_noise import InputNoise, InputNoiseError, perturbed_model
from edge.sim.camera_model import CameraModel
from edge.sim.car import CarParameters
from edge.sim.expert import ExpertPad
from edge.sim.settings import SimSettings, sim_settings
from edge.sim.simulation import SimReport, Simulation
from edge.sim.track import Track, TrackError
from runtime.config import RunConfig
from runtime.errors import ConfigError
from runtime.session import SessionOutcome, open_driver, run_session, say_now


@dataclass
class SimOutcome(SessionOutcome):
    report: SimReport | None = None


def drive(config: RunConfig, max_steps: int | None = None, say=say_now) -> SimOutcome:
    """The configured model (or gamepad) drives `sim.track` for `sim.laps`; prints the report
    and, with `sim.plot`, draws the trajectory. edge-run's "sim" rig (entry point). The
    simulated car arms itself (safety.require_arm is off: nobody stands beside it)."""
    if importlib.util.find_spec("pybullet") is None:
        raise ConfigError("the simulator needs its extra: pip install 'edge-drive[sim]'")
    sim = sim_settings(config)
    config = dataclasses.replace(config, safety=dataclasses.replace(config.safety, require_arm=False))
    with tempfile.TemporaryDirectory(prefix="edge-sim-") as scratch:
        if sim.noise_variance:
            config = _with_input_noise(config, sim, Path(scratch))
        return _drive(config, sim, max_steps, say)


def _with_input_noise(config: RunConfig, sim: SimSettings, scratch: Path) -> RunConfig:
    """The config with its model swapped for a copy that adds the paper's noise at the
    network's input (edge.input_noise), in `scratch`: the model file itself is not touched."""
    if not config.model.path:
        raise ConfigError("sim.noise_variance: noise at the model's input needs a model (--model)")
    noise = InputNoise(sim.noise_variance, sim.noise_channels, sim.noise_clip)
    try:
        proto = perturbed_model(config.model.path, noise)
    except InputNoiseError as error:
        raise ConfigError(f"sim.noise_variance: {error}") from None
    path = scratch / Path(config.model.path).name
    path.write_bytes(proto.SerializeToString())
    return dataclasses.replace(config, model=dataclasses.replace(config.model, path=str(path)))


def _drive(config: RunConfig, sim: SimSettings, max_steps: int | None, say) -> SimOutcome:
    driver, frame, gamepad = open_driver(config)
    try:
        track = Track.load(sim.track)
    except TrackError as error:
        raise ConfigError(f"sim.track: {error}") from None
    simulation = Simulation(
        track,
        # A model whose graph aligns depth gets the depth camera's own frames, as on the car.
        CameraModel(width=frame.raw_width, height=frame.raw_height, depth_aligned=not frame.aligns_in_graph),
        fps=config.camera.fps,
        laps=sim.laps,
        steering=config.steering,
        speed=config.speed,
        car=CarParameters(actuation_delay_s=sim.actuation_delay_ms / 1000.0),
        camera_noise_variance=sim.camera_noise_variance,
        delivered_fps=sim.delivered_fps,
        renderer=sim.renderer,
        expert_takeover_m=sim.expert_takeover_m,
    )
    if simulation.expert is not None:  # the expert's hand on the wheel, as a person's gamepad
        if gamepad is not None:
            raise ConfigError(
                "sim.expert_takeover_m: the expert holds the gamepad here; leave teleop.device out"
            )
        gamepad = ExpertPad(simulation.expert)
    with simulation:
        outcome = run_session(config, driver, simulation.source, simulation.port, gamepad, max_steps, say)
    report = simulation.report
    say(report.summary())
    if sim.plot:
        report.plot(track, sim.plot)
        say(f"edge-run: wrote {sim.plot}")
    return SimOutcome(outcome.result, outcome.telemetry, outcome.final_stop_delivered, report)
