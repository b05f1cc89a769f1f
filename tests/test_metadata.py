"""A model file's metadata is not trusted: every field mutated is either refused with one line
or, when accepted, still safe to drive and true to the graph."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from edge.metadata import MAX_STEERING_LIMIT_RAD, METADATA_KEY, MetadataError, ModelMetadata, check_graph
from runtime.errors import ModelError
from runtime.inference import OnnxPolicy

BUNDLED = Path(__file__).resolve().parent.parent / "edge/sim/models/early-lstm.onnx"


@pytest.fixture(scope="module")
def bundled():
    model = onnx.load(BUNDLED)
    text = next(prop.value for prop in model.metadata_props if prop.key == METADATA_KEY)
    session = ort.InferenceSession(str(BUNDLED), providers=["CPUExecutionProvider"])
    return model, json.loads(text), session


def leaves(value, path=()):
    """Every path into the JSON document, containers included."""
    yield path
    if isinstance(value, dict):
        for key, item in value.items():
            yield from leaves(item, (*path, key))
    elif isinstance(value, list):
        for index, item in enumerate(value):
            yield from leaves(item, (*path, index))


def replaced(document, path, value):
    document = copy.deepcopy(document)
    *parents, last = path
    target = document
    for key in parents:
        target = target[key]
    if value is DELETE:
        del target[last]
    else:
        target[last] = value
    return document


DELETE = object()


def mutations(original):
    """What a corrupt or hostile file may hold in place of one value."""
    yield from (None, DELETE, True, "x", "", -1, 0, 1e9, float("nan"), float("inf"), [], {}, [1, 2, 3])
    if isinstance(original, list):
        yield list(reversed(original))
        yield [*original, original[-1] if original else 0]
        yield original[:-1]
    if isinstance(original, int | float) and not isinstance(original, bool):
        yield -original
        yield original * 10
        yield str(original)
        yield float(original) + 0.5


def mutated_documents(document):
    for path in leaves(document):
        if not path or path[0] in ("format", "format_version"):
            continue
        original = document
        for key in path:
            original = original[key]
        for value in mutations(original):
            if value is DELETE and isinstance(path[-1], int):
                continue
            yield path, value, replaced(document, path, value)


def test_every_mutated_field_is_refused_with_one_line_or_accepted_safe_and_true(bundled):
    model, document, session = bundled
    tracebacks, dangerous, accepted, refused = [], [], 0, 0
    for path, value, mutated in mutated_documents(document):
        try:
            metadata = ModelMetadata.from_json(json.dumps(mutated))
            check_graph(metadata, session, "model")
        except MetadataError as error:
            refused += 1
            assert "\n" not in str(error)
            continue
        except Exception as error:  # noqa: BLE001 - what the test counts
            tracebacks.append((path, value, repr(error)))
            continue
        accepted += 1
        low, high = metadata.steering_limits_rad
        limits_ok = all(math.isfinite(x) for x in (low, high)) and -MAX_STEERING_LIMIT_RAD <= low < 0 < high
        if not (limits_ok and high <= MAX_STEERING_LIMIT_RAD):
            dangerous.append((path, value, metadata.steering_limits_rad))
    assert not tracebacks, tracebacks[:5]
    assert not dangerous, dangerous[:5]
    assert refused > 150 and accepted > 0  # units and shas may change, and harmless ones pass


@pytest.mark.parametrize(
    "limits", [[0.3, -0.3], [float("nan"), 0.3], [-5, 5], [-0.3, 0.0, 0.3], [-0.3, "0.3"], [0.0, 0.3]]
)
def test_a_model_file_with_steering_limits_that_do_not_limit_is_refused(bundled, tmp_path, limits):
    model, document, _ = bundled
    model = copy.deepcopy(model)
    for prop in model.metadata_props:
        if prop.key == METADATA_KEY:
            prop.value = json.dumps(dict(document, steering_limits_rad=limits))
    path = tmp_path / "lying.onnx"
    onnx.save(model, path)
    with pytest.raises(ModelError, match="steering_limits_rad"):
        OnnxPolicy(path)


def test_metadata_whose_frame_does_not_match_the_graph_inputs_is_refused(bundled):
    _, document, session = bundled
    frame = dict(document["frame"], raw_width=848, raw_height=480, downscale=4)
    with pytest.raises(MetadataError, match="rgb is uint8"):
        ModelMetadata.from_json(json.dumps(dict(document, frame=frame)))


def test_the_bundled_metadata_is_accepted_and_steps(bundled):
    _, document, session = bundled
    metadata = ModelMetadata.from_json(json.dumps(document))
    check_graph(metadata, session)
    feeds = {spec.name: np.zeros(spec.shape, np.dtype(spec.dtype)) for spec in metadata.inputs}
    steering = session.run(["steering"], feeds)[0]
    assert steering.shape == (1,) and np.isfinite(steering).all()
