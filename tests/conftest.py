"""Shared fixtures: the camera of the tests and synthetic RGB-D frames."""

from __future__ import annotations

import pytest

from edge.camera import Intrinsics


@pytest.fixture
def intrinsics() -> Intrinsics:
    """A D435i-like color camera at 848×480 (69°×42° field of view)."""
    return Intrinsics.from_fov(848, 480, 69.0, 42.0)
