"""Frozen simulator configs that serialise to JSON beside every dataset and result.

One `SimConfig` fixes the world: the block, the pusher, the physics settings and the noise a
real robot has. Presets: `SimConfig()` is the default (a 10 x 10 x 5 cm block, chosen because it
is well-conditioned, see README "Why this block"), `paper_block()` is the paper's
2.5 x 2.5 x 1.5 cm block.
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

    def validate(self):
        for name in ("radius", "speed", "duration", "friction"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"pusher.{name} must be positive, got {getattr(self, name)}")
        if self.standoff < 0:
            raise ConfigError(f"pusher.standoff must be >= 0, got {self.standoff}")
        if not 0 < self.height < 1:
            raise ConfigError(f"pusher.height must be a fraction in (0, 1), got {self.height}")


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """Solver settings; defaults chosen by `python -m sim.convergence` (see README)."""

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


@dataclasses.dataclass(frozen=True)
class SimConfig:
    block: BlockConfig = BlockConfig()
    pusher: PusherConfig = PusherConfig()
    physics: PhysicsConfig = PhysicsConfig()
    noise: NoiseConfig = NoiseConfig()

    def __post_init__(self):
        self.block.validate()
        self.pusher.validate()
        self.physics.validate()
        self.noise.validate()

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
            new[name] = dataclasses.replace(cur, **value) if isinstance(value, dict) else value
        return dataclasses.replace(self, **new)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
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
        sections = {"block": BlockConfig, "pusher": PusherConfig, "physics": PhysicsConfig, "noise": NoiseConfig}
        unknown = set(d) - set(sections)
        if unknown:
            raise ConfigError(f"unknown sim config section(s): {sorted(unknown)}")
        kwargs = {}
        for name, klass in sections.items():
            sub = dict(d.get(name, {}))
            fields = {f.name: f for f in dataclasses.fields(klass)}
            bad = set(sub) - set(fields)
            if bad:
                raise ConfigError(f"unknown field(s) in sim config section '{name}': {sorted(bad)}")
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


PRESETS = {"default": SimConfig, "paper_block": paper_block}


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
