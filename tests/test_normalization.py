"""Per-image normalization: RGB jointly, depth separately, each image on its own."""

from __future__ import annotations

import pytest
import torch

from edge.models.normalization import PerImageNormalization


def frames() -> torch.Tensor:
    torch.manual_seed(0)
    rgb = torch.rand(2, 3, 6, 7) * 200 + 20
    depth = torch.rand(2, 1, 6, 7) * 4
    return torch.cat((rgb, depth), dim=1)


def test_minmax_spans_zero_to_one_per_image_and_per_modality():
    out = PerImageNormalization("minmax")(frames())
    for image in out:
        for part in (image[:3], image[3:]):
            assert part.min().item() == pytest.approx(0.0, abs=1e-6)
            assert part.max().item() == pytest.approx(1.0, abs=1e-6)


def test_zscore_gives_zero_mean_unit_std_per_image_and_per_modality():
    out = PerImageNormalization("zscore")(frames())
    for image in out:
        for part in (image[:3], image[3:]):
            assert part.mean().item() == pytest.approx(0.0, abs=1e-5)
            assert part.std(unbiased=False).item() == pytest.approx(1.0, abs=1e-4)


def test_constant_image_stays_finite():
    out = PerImageNormalization("both")(torch.full((1, 4, 5, 5), 3.0))
    assert torch.isfinite(out).all()


def test_none_is_identity_and_unknown_mode_is_refused():
    x = frames()
    assert torch.equal(PerImageNormalization("none")(x), x)
    with pytest.raises(ValueError, match="minmax"):
        PerImageNormalization("l2")


def test_the_authors_zscore_divides_by_the_unbiased_std_as_their_code_does():
    """Their PerImageNormalization.zscore_normalization (multimodal-rgbd-agents, model_builder.py),
    written as they wrote it: torch's default (unbiased) std over C×H×W, floored at 1/√numel."""
    x = frames()

    def theirs(img):
        mean = img.mean(dim=(1, 2, 3), keepdim=True)
        stddev = img.std(dim=(1, 2, 3), keepdim=True)
        min_stddev = 1.0 / torch.sqrt(torch.tensor(img[0].numel(), dtype=torch.float32))
        return (img - mean) / torch.maximum(stddev, min_stddev)

    expected = torch.cat((theirs(x[:, :3]), theirs(x[:, 3:])), dim=1)
    authors = PerImageNormalization("zscore", zscore_unbiased=True)(x)
    assert torch.allclose(authors, expected, atol=1e-6)
    ours = PerImageNormalization("zscore")(x)
    assert not torch.allclose(ours, expected, atol=1e-3)  # the population std: 42 values a part here
    both = PerImageNormalization("both", zscore_unbiased=True)(x)
    assert torch.allclose(both[:, 3:].flatten(1).std(dim=1), torch.ones(2), atol=1e-5)
