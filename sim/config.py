"""Frozen simulator configs that serialise to JSON beside every dataset and result.

One `SimConfig` fixes the world: the block, the pusher, the physics settings and the noise a
real robot has. Presets: `SimConfig()` is the default (a 10 x 10 x 5 cm block, chosen because it
is well-conditioned, see docs/simulator.md "Why this block"), `paper_block()` is the paper's
2.5 x 2.5 x 1.5 cm block, `box_family()` a family of boxes whose extents are observable and whose
COM, block-table friction and mass are hidden, all sampled per object (`FamilyConfig`), and
`box_family_heldout()` the same family with extents outside the training range (generalisation),
`shape_family()` extruded polygons of any flat footprint (`ShapeFamilyConfig`, `sim.shapes`) and
`shape_family_heldout()` its held-out shapes (a class never trained on, and larger sizes).
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

CONFIG_VERSION = 1


class ConfigError(ValueError):
    """A config has an unknown field, a wrong type or an out-of-range value."""


@dataclasses.dataclass(frozen=True)
class BlockConfig:
    """The rigid block. Its COM offset is not here: it is hidden state, sampled per object."""

    size: tuple[float, float, float] = (0.10, 0.10, 0.05)  # full extents x, y, z [m]
    mass: float = 0.2  # [kg]
    friction: float = 0.5  # block-table sliding friction coefficient

    @property
    def half(self) -> tuple[float, float, float]:
        return tuple(0.5 * s for s in self.size)

    def validate(self):
        if len(self.size) != 3 or any(s <= 0 for s in self.size):
            raise ConfigError(f"block.size must be three positive extents, got {self.size}")
        if self.mass <= 0:
            raise ConfigError(f"block.mass must be positive, got {self.mass}")
        if self.friction <= 0:
            raise ConfigError(f"block.friction must be positive, got {self.friction}")


@dataclasses.dataclass(frozen=True)
class PusherConfig:
    """The pusher: a vertical capsule on a mocap body moving at constant speed for a fixed time.

    It starts `standoff` away from the block's face along the push line (so every push pushes for
    the whole duration) and cannot collide with the table (only an explicit block pair exists).
    It pushes low (30% of the block's height), as a robot would: pushing at height h tips a block
    whose COM lies closer than about friction * h to the leading edge.
    """

    radius: float = 0.005  # [m]
    speed: float = 0.10  # [m/s], the paper's 0.10 m/s
    duration: float = 1.5  # [s] of pusher motion
    friction: float = 0.3  # pusher-block sliding friction coefficient
    standoff: float = 0.001  # gap to the block surface at the start [m]
    height: float = 0.3  # height of the push above the table, as a fraction of the block's height
    # Issue 45: the full width [m] of a flat paddle across the push (a box `radius` thick, its face
    # square to the push), for the shape family only; 0: the capsule. A capsule's point contact lets
    # the object turn off it and slide past (a 25 cm push through the COM moves a shape 8-10 cm),
    # a paddle's face squares the object's face to itself and carries it (22-23 cm), docs/precise.md.
    width: float = 0.0

    def validate(self):
        for name in ("radius", "speed", "duration", "friction"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"pusher.{name} must be positive, got {getattr(self, name)}")
        if not (math.isfinite(self.width) and self.width >= 0):
            raise ConfigError(f"pusher.width must be >= 0 [m] (0: the capsule), got {self.width}")
        if self.standoff < 0:
            raise ConfigError(f"pusher.standoff must be >= 0, got {self.standoff}")
        if not 0 < self.height < 1:
            raise ConfigError(f"pusher.height must be a fraction in (0, 1), got {self.height}")


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """Solver settings; defaults chosen by `python -m sim.convergence` (see docs/simulator.md)."""

    timestep: float = 0.002  # [s]
    # 20 / 10: MJX and MuJoCo C then solve the same contact problem (float64: 0.0-0.1 mm apart);
    # at 4 / 4 both are accurate but their Newton solvers stop at different points (2 mm apart).
    iterations: int = 20
    ls_iterations: int = 10
    tolerance: float = 1e-8  # solver stops when the (rescaled) cost improves by less than this
    solver: str = "Newton"
    cone: str = "elliptic"  # pyramidal makes friction anisotropic in the world frame (NOTES.md)
    settle_time: float = 0.05  # [s] after the pusher stops and backs off, before observing

    def validate(self):
        if self.timestep <= 0 or self.timestep > 0.02:
            raise ConfigError(f"physics.timestep must be in (0, 0.02] s, got {self.timestep}")
        if self.iterations < 1 or self.ls_iterations < 1:
            raise ConfigError("physics.iterations and physics.ls_iterations must be >= 1")
        if not 0 < self.tolerance < 1:
            raise ConfigError(f"physics.tolerance must be in (0, 1), got {self.tolerance}")
        if self.solver not in ("Newton", "CG"):
            raise ConfigError(f"physics.solver must be 'Newton' or 'CG', got {self.solver!r}")
        if self.cone not in ("elliptic", "pyramidal"):
            raise ConfigError(f"physics.cone must be 'elliptic' or 'pyramidal', got {self.cone!r}")
        if self.settle_time < 0:
            raise ConfigError(f"physics.settle_time must be >= 0, got {self.settle_time}")


@dataclasses.dataclass(frozen=True)
class NoiseConfig:
    """Noise a real robot has; every field zero turns noise off. All Gaussian, seeded by a key."""

    contact_offset_std: float = 0.002  # jitter of the push line across itself [m]
    friction_rel_std: float = 0.05  # relative jitter of both friction coefficients, per push
    obs_xy_std: float = 0.001  # pose observation noise, position [m]
    obs_yaw_std: float = 0.01  # pose observation noise, yaw [rad]

    def validate(self):
        for f in dataclasses.fields(self):
            if getattr(self, f.name) < 0:
                raise ConfigError(f"noise.{f.name} must be >= 0, got {getattr(self, f.name)}")
        if self.friction_rel_std >= 0.5:
            raise ConfigError(f"noise.friction_rel_std must be < 0.5, got {self.friction_rel_std}")

    @property
    def is_zero(self) -> bool:
        return all(getattr(self, f.name) == 0 for f in dataclasses.fields(self))


def _range(name: str, value, dim: int | None = None) -> tuple:
    """A (lo, hi) pair (dim None) or a [dim] extent tuple as floats; ConfigError names the field."""
    try:
        t = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a tuple of numbers, got {value!r}") from None
    n = 2 if dim is None else dim
    if len(t) != n or not all(math.isfinite(v) for v in t):
        raise ConfigError(f"{name} must be {n} finite numbers, got {value!r}")
    return t


@dataclasses.dataclass(frozen=True)
class FamilyConfig:
    """A family of boxes, one sampled per object: extents observable, COM, friction and mass hidden.

    Per object: full extents (x, y, z) uniform in [size_min, size_max] per axis (observable: the
    dataset's `properties` are the half extents); the COM uniform in the object's footprint, the
    block-table friction coefficient uniform in `friction` and the mass uniform in `mass` (hidden:
    the dataset's `coms` and `dynamics`). With `heldout`, extents are instead drawn uniformly in
    [heldout_min, heldout_max] and kept only if at least one axis lies outside
    [size_min, size_max]: objects the models never saw, for generalisation tests.
    """

    size_min: tuple[float, float, float] = (0.06, 0.06, 0.03)  # [m]
    size_max: tuple[float, float, float] = (0.14, 0.14, 0.06)  # [m]
    friction: tuple[float, float] = (0.3, 0.7)  # block-table sliding friction coefficient
    mass: tuple[float, float] = (0.1, 0.5)  # [kg]
    heldout: bool = False
    heldout_min: tuple[float, float, float] = (0.045, 0.045, 0.025)  # [m]
    heldout_max: tuple[float, float, float] = (0.16, 0.16, 0.07)  # [m]

    def __post_init__(self):
        for name in ("size_min", "size_max", "heldout_min", "heldout_max"):
            object.__setattr__(self, name, _range(f"family.{name}", getattr(self, name), 3))
        for name in ("friction", "mass"):
            object.__setattr__(self, name, _range(f"family.{name}", getattr(self, name)))
        if not isinstance(self.heldout, bool):
            raise ConfigError(f"family.heldout must be true or false, got {self.heldout!r}")

    def validate(self):
        lo, hi = self.size_min, self.size_max
        if any(v <= 0 for v in lo) or any(a > b for a, b in zip(lo, hi)):
            raise ConfigError(f"family.size_min must be positive and <= family.size_max, got {lo} and {hi}")
        hlo, hhi = self.heldout_min, self.heldout_max
        if any(v <= 0 for v in hlo) or any(a > b for a, b in zip(hlo, lo)) or any(a < b for a, b in zip(hhi, hi)):
            raise ConfigError(f"family.heldout_min / heldout_max must be positive and contain "
                              f"[size_min, size_max], got {hlo} and {hhi}")
        if self.heldout and hlo == lo and hhi == hi:
            raise ConfigError("family.heldout needs heldout_min / heldout_max wider than size_min / size_max")
        for name in ("friction", "mass"):
            a, b = getattr(self, name)
            if not 0 < a <= b:
                raise ConfigError(f"family.{name} must be a range 0 < lo <= hi, got {(a, b)}")

    @property
    def mid_size(self) -> tuple[float, float, float]:
        return tuple(0.5 * (a + b) for a, b in zip(self.size_min, self.size_max))


@dataclasses.dataclass(frozen=True)
class ShapeFamilyConfig:
    """A family of flat objects of any footprint (`sim.shapes`), one sampled per object.

    Per object: a class uniform over `classes` ('convex': 3-8 vertices; 'L'; 'T'), a size across
    (the outline's diameter) uniform in `size`, a random rotation of the outline in its object
    frame, a full height uniform in `height` times min(1, least width / 8 cm) (narrow objects are
    flatter, or a COM near an edge tips them at rest) (all observable: the shape row's first 18 values);
    the COM uniform over the footprint's material at least `com_margin` inside its outline (an
    outline with no such room is drawn again), friction and mass uniform in their ranges (hidden).
    With `heldout`, objects are never-trained ones: half of them of the `heldout_classes` at sizes
    in range, half of the training classes at sizes in `heldout_size`.

    The defaults are the family a robot can finish (issue 36): 8-15 cm across, the COM 8 mm or more
    inside the outline. `shape_family_stress` is the first family (issue 28: 5-15 cm, a COM anywhere
    in the material), whose small objects run out of pushes and whose rim COMs tip; a config
    written before `com_margin` existed reads as 0, that family's.
    """

    classes: tuple[str, ...] = ("convex", "L")
    heldout_classes: tuple[str, ...] = ("T",)
    size: tuple[float, float] = (0.08, 0.15)  # across [m]
    heldout_size: tuple[float, float] = (0.15, 0.18)
    height: tuple[float, float] = (0.03, 0.06)  # full height [m]
    friction: tuple[float, float] = (0.3, 0.7)
    mass: tuple[float, float] = (0.1, 0.5)  # [kg]
    heldout: bool = False
    com_margin: float = 0.008  # [m]: the least distance of the COM from the outline

    def __post_init__(self):
        for name in ("classes", "heldout_classes"):
            v = getattr(self, name)
            if isinstance(v, str) or not all(isinstance(c, str) for c in v):
                raise ConfigError(f"shapes.{name} must be a list of class names, got {v!r}")
            object.__setattr__(self, name, tuple(v))
        for name in ("size", "heldout_size", "height", "friction", "mass"):
            object.__setattr__(self, name, _range(f"shapes.{name}", getattr(self, name)))
        if not isinstance(self.heldout, bool):
            raise ConfigError(f"shapes.heldout must be true or false, got {self.heldout!r}")
        m = self.com_margin
        if isinstance(m, bool) or not isinstance(m, (int, float)) or not math.isfinite(m) or not 0 <= m < 0.05:
            raise ConfigError(f"shapes.com_margin must be a distance in [0, 0.05) m, got {m!r}")
        object.__setattr__(self, "com_margin", float(m))

    def validate(self):
        known = ("convex", "L", "T")
        for name in ("classes", "heldout_classes"):
            bad = [c for c in getattr(self, name) if c not in known]
            if bad:
                raise ConfigError(f"shapes.{name}: unknown class(es) {bad}; choose from {list(known)}")
        if not self.classes:
            raise ConfigError("shapes.classes must name at least one class")
        if set(self.classes) & set(self.heldout_classes):
            raise ConfigError("shapes.heldout_classes must not repeat a training class")
        for name in ("size", "heldout_size", "height", "friction", "mass"):
            a, b = getattr(self, name)
            if not 0 < a <= b:
                raise ConfigError(f"shapes.{name} must be a range 0 < lo <= hi, got {(a, b)}")
        if self.heldout and not self.heldout_classes and self.heldout_size == self.size:
            raise ConfigError("shapes.heldout needs heldout_classes or a heldout_size other than size")


@dataclasses.dataclass(frozen=True)
class SimConfig:
    block: BlockConfig = BlockConfig()
    pusher: PusherConfig = PusherConfig()
    physics: PhysicsConfig = PhysicsConfig()
    noise: NoiseConfig = NoiseConfig()
    # None: every object is `block` with its own COM; else objects are sampled from the family
    # (`block` is then the family's middle object, the MJX base model the batch edits).
    family: FamilyConfig | None = None
    # None: boxes; else objects are extruded polygons sampled from this family (shape rows,
    # `sim.shapes`); `block` is then a box of the family's middle size and height.
    shapes: ShapeFamilyConfig | None = None

    def __post_init__(self):
        self.block.validate()
        self.pusher.validate()
        self.physics.validate()
        self.noise.validate()
        if self.family is not None:
            if not isinstance(self.family, FamilyConfig):
                raise ConfigError(f"family must be a FamilyConfig or None, got {type(self.family).__name__}")
            self.family.validate()
        if self.shapes is not None:
            if not isinstance(self.shapes, ShapeFamilyConfig):
                raise ConfigError(f"shapes must be a ShapeFamilyConfig or None, got {type(self.shapes).__name__}")
            if self.family is not None:
                raise ConfigError("a config has either a box family or a shape family, not both")
            self.shapes.validate()
        if self.pusher.width > 0 and self.shapes is None:
            raise ConfigError(f"pusher.width {self.pusher.width} (a paddle) is for the shape family only; boxes are "
                              "pushed with the capsule (width 0)")

    @property
    def n_push_steps(self) -> int:
        return int(round(self.pusher.duration / self.physics.timestep))

    @property
    def n_settle_steps(self) -> int:
        return int(round(self.physics.settle_time / self.physics.timestep))

    @property
    def n_steps(self) -> int:
        return self.n_push_steps + self.n_settle_steps

    @property
    def com_range(self) -> tuple[float, float]:
        """Half extents of the box the COM is sampled in (the footprint) [m]."""
        hx, hy, _ = self.block.half
        return hx, hy

    def replace(self, **sections) -> "SimConfig":
        """`cfg.replace(physics=dict(timestep=0.001))` or with config objects."""
        new = {}
        for name, value in sections.items():
            cur = getattr(self, name)
            if isinstance(value, dict):
                fresh = ShapeFamilyConfig if name == "shapes" else FamilyConfig
                value = dataclasses.replace(cur, **value) if cur is not None else fresh(**value)
            new[name] = value
        return dataclasses.replace(self, **new)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        if self.family is None:  # single-block configs serialise as before the family existed
            d.pop("family")
        if self.shapes is None:  # and box configs as before shapes existed
            d.pop("shapes")
        if self.pusher.width == 0:  # and capsule pushers as before the paddle existed
            d["pusher"].pop("width")
        d["version"] = CONFIG_VERSION
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SimConfig":
        d = dict(d)
        version = d.pop("version", CONFIG_VERSION)
        if version != CONFIG_VERSION:
            raise ConfigError(f"sim config version {version}, this code reads version {CONFIG_VERSION}")
        sections = {"block": BlockConfig, "pusher": PusherConfig, "physics": PhysicsConfig, "noise": NoiseConfig,
                    "family": FamilyConfig, "shapes": ShapeFamilyConfig}
        for optional in ("family", "shapes"):
            if d.get(optional, 0) is None:
                d.pop(optional)
        unknown = set(d) - set(sections)
        if unknown:
            raise ConfigError(f"unknown sim config section(s): {sorted(unknown)}")
        kwargs = {}
        for name, klass in sections.items():
            if name in ("family", "shapes") and name not in d:
                continue
            sub = dict(d.get(name, {}))
            fields = {f.name: f for f in dataclasses.fields(klass)}
            bad = set(sub) - set(fields)
            if bad:
                raise ConfigError(f"unknown field(s) in sim config section '{name}': {sorted(bad)}")
            if name == "shapes" and "com_margin" not in sub:
                sub["com_margin"] = 0.0  # written before the field: the COM anywhere in the material
            if "size" in sub:
                sub["size"] = tuple(float(s) for s in sub["size"])
            kwargs[name] = klass(**sub)
        return cls(**kwargs)


def paper_block(**sections) -> SimConfig:
    """The paper's block: 2.5 x 2.5 x 1.5 cm, 0.2 kg, with a 4 mm capsule pusher.

    Poorly conditioned in simulation (NOTES.md: pushes turn it 61 degrees on average and single
    pushes are near-chaotic), so it is a preset, not the default.
    """
    cfg = SimConfig(block=BlockConfig(size=(0.025, 0.025, 0.015), mass=0.2), pusher=PusherConfig(radius=0.004))
    return cfg.replace(**sections) if sections else cfg


def box_family(heldout: bool = False, **sections) -> SimConfig:
    """The box family (`FamilyConfig` defaults): 6-14 cm sides, 3-6 cm high, friction 0.3-0.7,
    mass 0.1-0.5 kg, COM uniform in the footprint. `block` is its middle object."""
    fam = FamilyConfig(heldout=heldout)
    block = BlockConfig(size=fam.mid_size, mass=0.5 * sum(fam.mass), friction=0.5 * sum(fam.friction))
    cfg = SimConfig(block=block, family=fam)
    return cfg.replace(**sections) if sections else cfg


def box_family_heldout(**sections) -> SimConfig:
    """`box_family` with extents outside its training range on at least one axis (4.5-16 cm sides,
    2.5-7 cm high); friction and mass in the same ranges."""
    return box_family(heldout=True, **sections)


# The first shape family (issue 28), kept as the stress family: small objects and rim COMs.
STRESS_SHAPES = dict(size=(0.05, 0.15), com_margin=0.0)


def shape_family(heldout: bool = False, stress: bool = False, **sections) -> SimConfig:
    """The shape family (`ShapeFamilyConfig` defaults): convex polygons (3-8 vertices) and L
    brackets 8-15 cm across, 3-6 cm high, friction 0.3-0.7, mass 0.1-0.5 kg, the COM uniform over
    the footprint's material at least 8 mm inside the outline. ``stress``: the first family,
    5-15 cm and a COM anywhere in the material (`shape_family_stress`). `block` is a box of its
    middle size."""
    fam = ShapeFamilyConfig(heldout=heldout, **(STRESS_SHAPES if stress else {}))
    side = 0.5 * sum(fam.size) / math.sqrt(2)
    block = BlockConfig(size=(side, side, 0.5 * sum(fam.height)), mass=0.5 * sum(fam.mass),
                        friction=0.5 * sum(fam.friction))
    cfg = SimConfig(block=block, shapes=fam)
    return cfg.replace(**sections) if sections else cfg


PADDLE_WIDTH = 0.08  # [m], the shape_family_paddle preset's paddle (8 cm across: about half the largest shape)


def shape_family_paddle(heldout: bool = False, **sections) -> SimConfig:
    """`shape_family` pushed with a flat paddle `PADDLE_WIDTH` wide (`PusherConfig.width`, issue 45)
    instead of the capsule."""
    cfg = shape_family(heldout=heldout)
    cfg = cfg.replace(pusher=dataclasses.replace(cfg.pusher, width=PADDLE_WIDTH))
    return cfg.replace(**sections) if sections else cfg


def shape_family_paddle_heldout(**sections) -> SimConfig:
    """`shape_family_paddle` on `shape_family_heldout`'s objects."""
    return shape_family_paddle(heldout=True, **sections)


def shape_family_heldout(**sections) -> SimConfig:
    """`shape_family`'s never-trained objects: T brackets in range and convex / L shapes 15-18 cm
    across, their COM 8 mm or more inside the outline too."""
    return shape_family(heldout=True, **sections)


def shape_family_stress(**sections) -> SimConfig:
    """The first shape family (issue 28), a stress test: 5-15 cm across, the COM anywhere in the
    material (small objects move little per push and run out of pushes; a COM on the rim tips)."""
    return shape_family(stress=True, **sections)


def shape_family_stress_heldout(**sections) -> SimConfig:
    """`shape_family_stress`'s never-trained objects (T brackets in range, 15-18 cm outlines)."""
    return shape_family(heldout=True, stress=True, **sections)


PRESETS = {"default": SimConfig, "paper_block": paper_block, "box_family": box_family,
           "box_family_heldout": box_family_heldout, "shape_family": shape_family,
           "shape_family_heldout": shape_family_heldout, "shape_family_stress": shape_family_stress,
           "shape_family_stress_heldout": shape_family_stress_heldout, "shape_family_paddle": shape_family_paddle,
           "shape_family_paddle_heldout": shape_family_paddle_heldout}


def preset(name: str) -> SimConfig:
    if name not in PRESETS:
        raise ConfigError(f"unknown sim preset {name!r}; choose from {sorted(PRESETS)}")
    return PRESETS[name]()


def array_module(*arrays):
    """jax.numpy if any argument is a jax array (or tracer), else numpy: for helpers that serve both."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def angle_wrap(a):
    """Wrap angles to [-pi, pi). Works on floats, numpy and jax arrays."""
    return (a + math.pi) % (2 * math.pi) - math.pi
