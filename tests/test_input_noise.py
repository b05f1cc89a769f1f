"""The paper's noise at the model's input (edge.input_noise): where it lands, its units, its
range, one definition for the closed loop and the analysis, and the car's file untouched."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from edge.input_noise import DEPTH_CLIP_M, PERTURBATION_KEY, InputNoise, InputNoiseError, perturbed_model
from edge.metadata import read_metadata
from edge.preprocess import frame_feeds
from edge.preprocess_graph import Downscaler
from edge.synthetic_frames import synthetic_frames

MODELS = Path(__file__).resolve().parent.parent / "edge" / "sim" / "models"
EARLY, RGB = MODELS / "early-lstm.onnx", MODELS / "rgb-lstm.onnx"


def _step(proto, model: Path, seed: int = 0):
    """One step of `proto` on a synthetic frame: (outputs by name, clean rgb_small as float
    [1, 3, h, w], clean depth_small as float [1, h, w])."""
    spec = read_metadata(model).frame
    rgb, depth = next(synthetic_frames(spec, 1, seed=seed))
    session = ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"])
    feeds = frame_feeds(rgb, depth, {i.name for i in session.get_inputs()})
    for item in session.get_inputs():
        if item.name.startswith("state_"):
            feeds[item.name] = np.zeros([1, item.shape[1]], np.float32)
    outputs = dict(zip([o.name for o in session.get_outputs()], session.run(None, feeds), strict=True))
    small_rgb, small_depth = Downscaler(spec)(rgb, depth)
    return (
        outputs,
        small_rgb.transpose(2, 0, 1)[None].astype(np.float32),
        small_depth[None].astype(np.float32),
    )


def test_the_noise_lands_at_the_network_input_in_model_units():
    units = read_metadata(EARLY).frame.depth_units_m
    outputs, rgb, depth = _step(perturbed_model(EARLY, InputNoise(0.2, clip=False), expose=True), EARLY)
    rgb_noise = (outputs["noisy_rgb"] - rgb) / 255.0  # RGB in [0, 1]
    depth_noise = (outputs["noisy_depth"] - depth) * units  # metres
    for noise in (rgb_noise, depth_noise):
        assert abs(noise.mean()) < 0.01
        assert noise.var() == pytest.approx(0.2, rel=0.05)
    assert np.corrcoef(rgb_noise[0, 0].ravel()[: depth_noise.size], depth_noise.ravel())[0, 1] < 0.05


@pytest.mark.parametrize("channels", ["rgb", "depth"])
def test_the_other_channel_stays_exactly_clean(channels):
    outputs, rgb, depth = _step(perturbed_model(EARLY, InputNoise(0.3, channels), expose=True), EARLY)
    noisy, clean = ("noisy_depth", depth) if channels == "rgb" else ("noisy_rgb", rgb)
    assert np.array_equal(outputs[noisy], clean)
    touched, original = ("noisy_rgb", rgb) if channels == "rgb" else ("noisy_depth", depth)
    assert not np.array_equal(outputs[touched], original)


def test_clipped_noise_stays_in_the_valid_range_and_unclipped_leaves_it():
    units = read_metadata(EARLY).frame.depth_units_m
    clipped, _, _ = _step(perturbed_model(EARLY, InputNoise(0.3), expose=True), EARLY)
    assert clipped["noisy_rgb"].min() == 0.0 and clipped["noisy_rgb"].max() == 255.0
    assert clipped["noisy_depth"].min() == 0.0 and clipped["noisy_depth"].max() * units <= DEPTH_CLIP_M + 1e-3
    unclipped, _, _ = _step(perturbed_model(EARLY, InputNoise(0.3, clip=False), expose=True), EARLY)
    assert unclipped["noisy_rgb"].min() < -50 and unclipped["noisy_rgb"].max() > 300
    assert unclipped["noisy_depth"].min() < 0


def test_fresh_noise_every_step_and_the_same_run_again_for_the_same_seed():
    def two_steps(seed):
        proto = perturbed_model(RGB, InputNoise(0.1, seed=seed), expose=True)
        session = ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"])
        rgb, _ = next(synthetic_frames(read_metadata(RGB).frame, 1))
        feeds = frame_feeds(rgb, None, {i.name for i in session.get_inputs()})
        for item in session.get_inputs():
            if item.name.startswith("state_"):
                feeds[item.name] = np.zeros([1, item.shape[1]], np.float32)
        index = [o.name for o in session.get_outputs()].index("noisy_rgb")
        return [session.run(None, feeds)[index] for _ in range(2)]

    first, second = two_steps(1)
    assert not np.array_equal(first, second)  # the same frame, new noise
    again = two_steps(1)
    assert np.array_equal(first, again[0]) and np.array_equal(second, again[1])
    assert not np.array_equal(first, two_steps(2)[0])


def test_the_analysis_draws_the_same_noise_as_the_closed_loop():
    """One definition: InputNoise.apply on model-unit frames adds what the perturbed model adds
    at its input, value for value."""
    noise = InputNoise(0.2, clip=False, seed=4)
    units = read_metadata(EARLY).frame.depth_units_m
    outputs, rgb, depth = _step(perturbed_model(EARLY, noise, expose=True), EARLY)
    frames = np.concatenate((rgb / 255.0, depth[:, None] * units), axis=1).astype(np.float32)
    applied = noise.apply(frames) - frames
    np.testing.assert_allclose(applied[:, :3], (outputs["noisy_rgb"] - rgb) / 255.0, atol=1e-5)
    np.testing.assert_allclose(applied[:, 3], (outputs["noisy_depth"] - depth) * units, atol=1e-5)


def test_the_cars_file_is_untouched_and_steers_as_before():
    before = hashlib.sha256(EARLY.read_bytes()).hexdigest()
    clean_outputs, _, _ = _step(perturbed_model(EARLY, InputNoise(0.0)), EARLY)
    noisy = perturbed_model(EARLY, InputNoise(0.3))
    noisy_outputs, _, _ = _step(noisy, EARLY)
    plain_outputs, _, _ = _step(__import__("onnx").load(EARLY), EARLY)
    assert hashlib.sha256(EARLY.read_bytes()).hexdigest() == before
    assert clean_outputs["steering"] == plain_outputs["steering"]  # variance 0: the model itself
    assert noisy_outputs["steering"] != plain_outputs["steering"]
    assert any(item.key == PERTURBATION_KEY for item in noisy.metadata_props)


def test_refusals_say_what_is_wrong(tmp_path):
    with pytest.raises(InputNoiseError, match="sees no depth"):
        perturbed_model(RGB, InputNoise(0.1, channels="depth"))
    with pytest.raises(InputNoiseError, match="choose one of rgbd, rgb, depth"):
        InputNoise(0.1, channels="ir")
    with pytest.raises(InputNoiseError, match="outside"):
        InputNoise(-0.1)
    missing = tmp_path / "nothing.onnx"
    with pytest.raises(InputNoiseError, match="nothing.onnx"):
        perturbed_model(missing, InputNoise(0.1))


def test_the_simulator_drives_a_noisy_copy_and_leaves_the_model_alone(tmp_path):
    from edge.sim.closed_loop import drive
    from runtime.config import load_config

    model = tmp_path / "early-lstm.onnx"
    model.write_bytes(EARLY.read_bytes())
    overrides = {"model.path": str(model), "camera.source": "sim", "sim.track": "test-hall"}
    clean = drive(load_config(None, overrides), max_steps=12)
    noisy = drive(load_config(None, {**overrides, "sim.noise_variance": 0.3}), max_steps=12)
    assert not np.array_equal(clean.telemetry["steering_rad"], noisy.telemetry["steering_rad"])
    assert model.read_bytes() == EARLY.read_bytes() and sorted(tmp_path.iterdir()) == [model]
    rgb_only = {**overrides, "sim.noise_variance": 0.1, "sim.noise_channels": "depth", "model.path": str(RGB)}
    from runtime.errors import ConfigError

    with pytest.raises(ConfigError, match="sim.noise_variance: .*sees no depth"):
        drive(load_config(None, rgb_only), max_steps=2)


def test_noise_past_the_papers_goes_as_far_as_the_simulator_allows():
    """noise-to-failure drives variances up to 16: the simulator's config and the noise agree."""
    from edge.input_noise import MAX_VARIANCE, InputNoise, InputNoiseError
    from runtime.config import load_config

    InputNoise(2.0)  # noise-to-failure's step past 1
    load_config(None, {"sim.noise_variance": MAX_VARIANCE})
    with pytest.raises(InputNoiseError):
        InputNoise(MAX_VARIANCE * 1.5)
