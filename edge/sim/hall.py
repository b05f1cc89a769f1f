"""How a simulated hall looks: the track's pipes, the floor, the light, the room around the track
and what stands in it, and the camera's exposure. The World builds a track inside a Hall.

Two presets and a random draw:
- "paper": what the paper's car drove in: both track boundaries the same pipe colour, inside a
  hall with walls, windows and furniture-like boxes and standing people-like cylinders outside
  the track. A model cannot tell left from right by colour; it must see the geometry.
- "classic": the first simulator's look (blue left wall, red right wall, an empty white void):
  the side of the track is written in colour, which no real hall offers. Kept for comparison.
- `Hall.randomized(rng)`: domain randomization for training drives: pipe colour (any hue, now
  and then unlike on the two sides), floor texture, tint and shade, light direction and strength,
  wall colour and height, clutter, exposure and white balance all drawn afresh.

A track file chooses with `"hall": "classic"` or a dict of fields (with an optional "preset" to
start from); without one it gets "paper".
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from edge.errors import EdgeError

FLOORS = ("concrete", "tiles", "carpet", "linoleum", "plain")
# Pipe colours seen in halls: grey and white plastic, black rubber, orange and yellow
# insulation, galvanized silver, blue.
PIPE_COLOURS = (
    (0.55, 0.55, 0.58),
    (0.85, 0.85, 0.82),
    (0.12, 0.12, 0.13),
    (0.85, 0.45, 0.12),
    (0.85, 0.75, 0.2),
    (0.68, 0.7, 0.72),
    (0.2, 0.3, 0.6),
)


class HallError(EdgeError, ValueError):
    pass


def _hsv(hue: float, saturation: float, value: float) -> np.ndarray:
    """RGB of a colour given as hue, saturation, value (each 0..1)."""
    import colorsys

    return np.asarray(colorsys.hsv_to_rgb(hue, saturation, value))


@dataclass(frozen=True)
class Hall:
    pipe_rgb: tuple[float, float, float] = PIPE_COLOURS[1]  # white plastic
    right_pipe_rgb: tuple[float, float, float] | None = None  # None: both sides alike
    branch_rgb: tuple[float, float, float] | None = None  # corridors leaving the track; None: pipes'
    # Striped pipes (hazard tape, two-tone insulation): every other `stripe_m` of both sides in
    # this colour. `randomized` never draws stripes: they are for halls outside training.
    pipe_stripe_rgb: tuple[float, float, float] | None = None
    stripe_m: float = 0.2
    wall_height_m: float | None = None  # pipe height; None: the track file's
    floor: str | None = None  # None: the track file's (concrete without one)
    floor_shade: float = 1.0  # brightness of the floor texture (1 = as generated)
    floor_rgb: tuple[float, float, float] = (1.0, 1.0, 1.0)  # per-channel tint of the floor
    light_direction: tuple[float, float, float] | None = None  # None: the track file's light
    ambient: float | None = None  # light coefficients; None: the renderer's defaults
    diffuse: float | None = None
    room: bool = True  # walls around the floor, with windows
    room_rgb: tuple[float, float, float] = (0.78, 0.76, 0.72)
    room_height_m: float = 3.0
    windows: int = 4
    boxes: int = 10  # furniture-like boxes outside the track
    people: int = 5  # standing people-like cylinders outside the track
    clearance_m: float = 0.6  # how far from the track's edge the clutter keeps
    exposure: float = 1.0  # a gain on the rendered RGB
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)  # per-channel gains
    seed: int = 0  # where the clutter stands and what colour it is

    def __post_init__(self) -> None:
        if self.floor is not None and self.floor not in FLOORS:
            raise HallError(f"hall floor: unknown {self.floor!r}; choose one of {', '.join(FLOORS)}")
        if not self.stripe_m >= 0.2:
            raise HallError(f"hall stripe_m = {self.stripe_m!r}: stripes of at least 0.2 m (a pipe segment)")

    @classmethod
    def preset(cls, name: str) -> Hall:
        if name == "paper":
            return cls()
        if name == "classic":
            return cls(
                pipe_rgb=(0.15, 0.2, 0.7),
                right_pipe_rgb=(0.7, 0.15, 0.15),
                branch_rgb=(0.3, 0.5, 0.3),
                room=False,
                windows=0,
                boxes=0,
                people=0,
            )
        raise HallError(f"hall: unknown preset {name!r}; choose paper or classic")

    @classmethod
    def of(cls, extras: dict) -> Hall:
        """The hall a track file asks for (its `hall` entry): a preset name or a dict."""
        spec = extras.get("hall", "paper")
        if isinstance(spec, str):
            return cls.preset(spec)
        if not isinstance(spec, dict):
            raise HallError(f"hall: expected a preset name or a table, got {spec!r}")
        values = dict(spec)
        base = cls.preset(values.pop("preset", "paper"))
        known = {field.name for field in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise HallError(f"hall: unknown keys {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        for key in (
            "pipe_rgb",
            "right_pipe_rgb",
            "floor_rgb",
            "branch_rgb",
            "pipe_stripe_rgb",
            "light_direction",
            "room_rgb",
            "white_balance",
        ):
            if values.get(key) is not None:
                values[key] = tuple(float(v) for v in values[key])
        return replace(base, **values)

    @classmethod
    def randomized(cls, rng: np.random.Generator) -> Hall:
        """A hall drawn for a training drive: everything a real hall can vary in, wider than
        any one hall: pipes of the common colours or of any hue (a model must not learn one
        colour), now and then the two sides unlike; any floor, tinted; light from dim to bright
        and from any side; exposure and white balance off by as much as an auto-exposure is."""
        azimuth, elevation = rng.uniform(0, 2 * math.pi), rng.uniform(math.radians(15), math.radians(85))
        direction = (
            math.cos(elevation) * math.cos(azimuth),
            math.cos(elevation) * math.sin(azimuth),
            math.sin(elevation),
        )

        def pipe() -> tuple[float, float, float]:
            if rng.random() < 0.5:  # a common pipe colour, a little off
                rgb = np.asarray(PIPE_COLOURS[rng.integers(len(PIPE_COLOURS))]) * rng.uniform(0.8, 1.15)
            else:  # any hue, from grey to saturated, dark to light
                rgb = _hsv(rng.uniform(0, 1), rng.uniform(0, 0.9), rng.uniform(0.12, 0.95))
            return tuple(float(v) for v in np.clip(rgb + rng.normal(0, 0.03, 3), 0.02, 1.0).round(3))

        floor_tint = _hsv(rng.uniform(0, 1), rng.uniform(0, 0.45), 1.0)
        return cls(
            pipe_rgb=pipe(),
            right_pipe_rgb=pipe() if rng.random() < 0.15 else None,
            wall_height_m=float(rng.uniform(0.15, 0.35)),
            floor=str(rng.choice(FLOORS)),
            floor_shade=round(float(rng.uniform(0.4, 1.4)), 2),
            floor_rgb=tuple(float(v) for v in (floor_tint / floor_tint.max()).round(2)),
            light_direction=direction,
            ambient=float(rng.uniform(0.15, 0.85)),
            diffuse=float(rng.uniform(0.1, 0.7)),
            room_rgb=tuple(np.clip(rng.uniform(0.25, 0.95) + rng.normal(0, 0.08, 3), 0, 1).round(3)),
            room_height_m=float(rng.uniform(2.5, 5.0)),
            windows=int(rng.integers(0, 7)),
            boxes=int(rng.integers(0, 16)),
            people=int(rng.integers(0, 9)),
            clearance_m=float(rng.uniform(0.4, 1.0)),
            exposure=float(rng.uniform(0.45, 1.35)),
            white_balance=tuple(np.clip(rng.normal(1.0, 0.08, 3), 0.8, 1.2).round(3)),
            seed=int(rng.integers(1 << 31)),
        )

    @property
    def colour_gain(self) -> np.ndarray | None:
        """Per-channel gain on the rendered RGB, or None when it is 1 (no work per frame)."""
        gain = self.exposure * np.asarray(self.white_balance, np.float32)
        return None if np.allclose(gain, 1.0) else gain.astype(np.float32)

    def to_dict(self) -> dict:
        return asdict(self)
