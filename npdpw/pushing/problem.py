"""The pushing POMDP every planner searches (paper Section IV): `PushProblem`.

The problem: a block at pose (x, y, yaw) on a `sim.tables.Table`; an action is one push, a
*world-frame* angle in [0, 2 pi) (the paper samples actions uniformly in world coordinates); the
models see the angle relative to the block, ``angle_wrap(action - yaw)``. With models trained on
the contact-offset action (``action_dim`` 2, issue 20) an action is (world angle, offset [m]): the
push line runs ``offset`` across itself from the block's centre (`sim.push`), sampled uniform in
[-f, f] x `sim.push.offset_bound` at the belief's yaw with f = ``PushProblem.offset_fraction``;
the models read (relative angle, offset). The action's size follows the models
(`npdpw.pushing.Models.action_dim`); angle-only models plan exactly as before. A push observation
is the new world pose, composed from the block-frame outcome (dx, dy, dyaw) a model predicts
(`sim.push.compose`). The reward of a transition is Eq. 1 at the new pose (`Table.reward`); a
belief is terminal when the block is off the table or in the goal (the fall test).

Rollouts (Algorithm 1's Rollout at a new node) run ``rollout_depth`` pushes from the new belief
under the planner's model (NPT: with one z drawn from the child's q; PFT: from one sampled
particle), either greedy (the best of ``rollout_candidates`` random actions by predicted mean
reward, plus the leaf value) or uniformly random; `PushProblem.leaf` is the cost-to-go where a
rollout stops short of a terminal pose.

Used by every planner of the package (`npt`, `pft`, `baselines`, `cem`) and by `registry`, which
builds one `PushProblem` per agent from the search settings. It imports no other room of the
package.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp

from npdpw.models import pnp as pnp_lib
from sim.push import compose, offset_bound
from sim.shapes import SHAPE_VERTICES
from sim.tables import DISTANCE_WEIGHT, GOAL_REWARD, YAW_ARM, Table, yaw_error, yaw_symmetry


TWO_PI = 2.0 * math.pi
ACTION_DIMS = pnp_lib.ACTION_DIMS  # (world angle,) as the paper; (world angle, contact offset [m]), issue 20
ROLLOUT_POLICIES = ("greedy", "random")
LEAF_VALUES = ("none", "euclidean", "geodesic", "learned")
# How NPT-DPW's tree reads the PNP's latent z (`PushProblem.npt_latent`).
NPT_LATENTS = ("sample", "mean", "rollout_mean")
# How a rollout draws its random numbers (`PushProblem.rollout_draws`).
ROLLOUT_DRAWS = ("per_push", "batched")
# What NPT-DPW's rollout predicts pushes with (`PushProblem.rollout_model`).
ROLLOUT_MODELS = ("model", "distilled")


# ----------------------------------------------------------------------------------------------
# The problem: geometry, reward, terminal test, rollouts.


@dataclasses.dataclass(frozen=True)
class PushProblem:
    """The static (hashable) part of the pushing POMDP shared by every belief model.

    Attributes:
      table: the table (start, goal, Eq. 1 reward).
      com_range: half extents (hx, hy) [m] of the box the COM lies in (the block's footprint).
      rollout_depth: pushes of the rollout estimate at a new node (0: value 0, as Algorithm 1's
        depth-0 return).
      rollout_policy: "greedy" (best of ``rollout_candidates`` random angles by the model's mean
        outcome) or "random" (uniform angle).
      rollout_candidates: angles scored per greedy rollout step.
      discount: gamma of the rollout return (the paper's 0.8; use the planner's).
      rollout_extra: None: every rollout runs ``rollout_depth`` pushes; k >= 0: the new node's
        remaining tree depth plus k pushes, at most ``rollout_depth`` (k = 0: Algorithm 1's
        ``Rollout(hao, d - 1)``, every return spans the tree's depth).
      leaf_value: the cost-to-go heuristic added where a rollout stops short of a terminal pose
        (`leaf`): "none" (Algorithm 1: the return of the rollout's pushes only), "euclidean" or
        "geodesic" (the Eq. 1 return of reaching the goal at ``leaf_speed``, over the straight or
        the within-table distance, `Table.geodesic_distance`), or "learned" (``value_net``, a
        network trained to predict the geodesic rollout's return, `npdpw.models.value`; issue
        37). With a leaf value the greedy rollout policy also scores a candidate by reward +
        gamma * leaf value.
      leaf_speed: progress per push [m] the leaf heuristic assumes (> 0; the default block moves
        about 0.11 m per push).
      observed_start: PFT-DPW's filter update on a real push (`PFTAgent.observe`) widens the
        supervised likelihood by the observation noise of the pose the push started from
        (`start_noise_variance`): the models were trained on pushes from an exact start, but a
        closed-loop transition runs from one noisy observation to the next. False: the
        likelihood as trained (every sweep before issue 18).
      decoder_calibration: the PNP planners (NPT-DPW, its ablation, greedy) multiply the decoder's
        outcome sd by the factor fitted on closed-loop pushes and stored with the checkpoint
        (`npdpw.models.pnp.load_calibration`; `make_agent` applies it, `Models.pnp_std_scale`). False, or
        a checkpoint without one: the decoder as trained (every sweep before issue 18's fix).
      offset_fraction: f in [0, 1]: with 2-D actions a sampled offset is uniform in
        [-f, f] x `offset_bound` at the belief pose's yaw (``com_range`` as the block's half
        extents). 0.8, the data's (`sim.datagen --offset-fraction`): the models saw no offset beyond
        it, and 20% of the reach is the slack that keeps an offset planned at the observed yaw
        within the face at the true one (a yaw error under about 0.14 rad for a square block).
        Unused with 1-D actions.
      action_dim: 1: an action is a world angle [1] (the paper); 2: (world angle, offset [m])
        [2]; 3: (world angle, offset [m], length [m]) [3], a push of chosen length (issue 45).
        `make_agent` sets it from the models (`Models.action_dim`).
      length_range: (lo, hi) [m]: with 3-D actions a sampled push length is uniform in it (the
        range the models were trained on, `npdpw.models.pnp.FeatureStats.length_range`; `make_agent`
        sets it). None with 1-D and 2-D actions.
      fall_at_com: the particle planners (PFT-DPW, the oracle) judge a simulated fall by the
        particle's COM leaving the table, as the world does (`ExperimentConfig.fall_test` "com"),
        instead of the block's centre. The PNP planners cannot see the COM and keep the centre's
        test. Off in both presets: it did not reduce falls in closed loop (docs/task.md).
      resample_particles: PFT-DPW with N > 1 particles (``pft<N>``) plans with the resampling
        filter (`npdpw.pushing.RESAMPLING_FILTER`, as ``pft<N>rs``), in the tree and on real
        pushes. On in the lookahead preset (issue 27: without it the filter collapses to one or
        two particles and PFT-DPW(30) fell in 19-25% of trials on the narrow tables where the
        oracle fell in 0-6%), off in alg1 (the paper preset's PFT-DPW, whose verdicts stand).
        Not for an object family (its jitter is set for COM particles).
      npt_latent: how NPT-DPW's tree reads the PNP's latent z: "sample" (Algorithm 1: each tree
        step draws one z ~ q(z | h) from its node's q, and the rollout after it keeps that z),
        "mean" (the mean of q in both: a certainty-equivalent search over the latent, the outcomes
        still drawn from the decoder), or "rollout_mean" (a drawn z in the step, q's mean in the
        rollout). The other planners do not read it.
      fall_margin: [m] a simulated fall where no COM is at hand (NPT-DPW, and the particle planners
        without ``fall_at_com``): the block counts as fallen once a point ``fall_margin`` from its
        centre, in any of 8 directions, leaves the table: a shape's COM may sit that far from its
        centroid. 0 (every preset): the centre's test, Eq. 1's.
      value_net: the `npdpw.models.value.LeafValueNet` that ``leaf_value`` "learned" reads
        (`make_agent` gives NPT-DPW the run's ``value/pnp.npz``, the particle planners its
        ``value/supervised.npz``); None otherwise. Position goals only.
      rollout_model: what NPT-DPW's rollout predicts its pushes with: "model" (the PNP's decoder,
        the presets but lookahead_fast and lookahead_fast2) or "distilled" (``rollout_net``, a narrower decoder distilled from it,
        `npdpw.models.distilled`; issue 37). The tree's own outcomes stay the PNP's; the other
        planners do not read it.
      rollout_net: the `npdpw.models.distilled.RolloutDecoderNet` that ``rollout_model``
        "distilled" reads (`make_agent` gives NPT-DPW the run's ``rollout_decoder/pnp.npz``).
      rollout_draws: how `rollout` draws its random numbers: "per_push" (every preset but
        lookahead_fast and lookahead_fast2: each push splits its key and draws its candidate actions and its outcome
        noise on its own) or "batched" (all of them in two calls before the first push: the same
        distribution, other random numbers, fewer random-bit kernels; issue 37). `rollout` is
        NPT-DPW's (and the value training's); the particle planners roll out through
        `npdpw.search.particles` and do not read it.
      npt_history: the history slots of the beliefs NPT-DPW's tree holds while the root's real
        pushes plus the tree's depth fit in them (0, every preset but lookahead_fast2: the agent's
        full capacity, ``max_history`` + the tree's depth, 15 in the lookahead presets). The encoder
        then reads that many slots, not 15, in a trial's first pushes (lookahead_fast2: 8; issue 37). Not bit for bit: at 3-8
        nodes a call the encoder's matmuls round differently over 8 slots than over 15 (q's last
        bits). Read by `NPTAgent` alone.
      aimed_fraction: with 3-D actions (issue 45), the share of sampled actions aimed at the goal
        (`aimed_actions`: the angle about the way to the goal, the length about the distance left);
        the rest uniform. 0 (every preset but shapes and precise): all uniform. Read where the
        sampler knows the pose (the widening, PFT-DPW's and the per-push rollouts, greedy); CEM's
        and the batched rollout's draws stay uniform.
      leaf_turn: with a pose goal (`Table.goal_yaw`), the turn per push [rad] the leaf heuristic
        assumes for the yaw error (> 0). Not a search preset's field: tables without a goal yaw
        never read it.
    """

    table: Table
    com_range: tuple[float, float] = (0.05, 0.05)
    rollout_depth: int = 3
    rollout_policy: str = "greedy"
    rollout_candidates: int = 8
    discount: float = 0.8
    rollout_extra: int | None = None
    leaf_value: str = "none"
    leaf_speed: float = 0.1
    observed_start: bool = False
    decoder_calibration: bool = False
    offset_fraction: float = 0.8
    action_dim: int = 1
    leaf_turn: float = 0.3
    fall_at_com: bool = False
    resample_particles: bool = False
    yaw_period: float | None = None
    npt_latent: str = "sample"
    fall_margin: float = 0.0
    value_net: Any = None
    rollout_model: str = "model"
    rollout_net: Any = None
    rollout_draws: str = "per_push"
    npt_history: int = 0
    length_range: tuple[float, float] | None = None
    aimed_fraction: float = 0.0

    def __post_init__(self):
        if not isinstance(self.table, Table):
            raise TypeError(f"PushProblem.table must be a sim.tables.Table, got {type(self.table).__name__}")
        self.check_rollout(self.rollout_depth, self.rollout_policy, self.rollout_candidates, self.rollout_extra,
                           self.leaf_value, self.leaf_speed, self.observed_start, self.decoder_calibration,
                           self.offset_fraction, self.fall_at_com, self.resample_particles, self.npt_latent,
                           self.fall_margin, self.rollout_model, self.rollout_draws, self.npt_history,
                           self.aimed_fraction)
        if self.action_dim not in ACTION_DIMS:
            raise ValueError(f"PushProblem.action_dim must be one of {ACTION_DIMS}, got {self.action_dim!r}")
        if (self.action_dim == 3) != (self.length_range is not None):
            raise ValueError(f"PushProblem.length_range (lo, hi) [m] goes with 3-D actions (angle, offset, length) "
                             f"only, got {self.length_range!r} with action_dim {self.action_dim}")
        if self.length_range is not None:
            lo, hi = (float(v) for v in self.length_range)
            if not (0.0 < lo <= hi):
                raise ValueError(f"PushProblem.length_range must be 0 < lo <= hi [m], got {self.length_range!r}")
            object.__setattr__(self, "length_range", (lo, hi))
        object.__setattr__(self, "leaf_speed", float(self.leaf_speed))
        object.__setattr__(self, "offset_fraction", float(self.offset_fraction))
        if not (0.0 < self.discount <= 1.0):
            raise ValueError(f"PushProblem.discount must be in (0, 1], got {self.discount!r}")
        object.__setattr__(self, "com_range", tuple(float(v) for v in self.com_range))
        if not (isinstance(self.leaf_turn, (int, float)) and math.isfinite(self.leaf_turn) and self.leaf_turn > 0):
            raise ValueError(f"PushProblem.leaf_turn must be a turn [rad] per push > 0, got {self.leaf_turn!r}")
        object.__setattr__(self, "leaf_turn", float(self.leaf_turn))
        if self.leaf_value == "learned":
            if self.value_net is None:
                raise ValueError("PushProblem.leaf_value 'learned' needs a value_net (train one: python train.py --preset value)")
            if self.table.pose_goal:
                raise ValueError(f"PushProblem.leaf_value 'learned' reads position goals only; table "
                                 f"'{self.table.name}' has a goal yaw")
        if self.rollout_model == "distilled" and self.rollout_net is None:
            raise ValueError("PushProblem.rollout_model 'distilled' needs a rollout_net (train one: "
                             "python train.py --preset rollout_decoder)")

    @property
    def symmetry(self) -> float:
        """The period [rad] the block's yaw counts modulo for a pose goal (`sim.tables.yaw_symmetry`
        of the half extents ``com_range``: 90 degrees for a square block), or ``yaw_period`` where
        set (the shape family: 2 pi, its sampled outlines have no rotational symmetry)."""
        return yaw_symmetry(self.com_range) if self.yaw_period is None else self.yaw_period

    @staticmethod
    def check_rollout(rollout_depth, rollout_policy, rollout_candidates, rollout_extra, leaf_value="none",
                      leaf_speed=0.1, observed_start=False, decoder_calibration=False, offset_fraction=0.8,
                      fall_at_com=False, resample_particles=False, npt_latent="sample",
                      fall_margin=0.0, rollout_model="model", rollout_draws="per_push", npt_history=0,
                      aimed_fraction=0.0) -> None:
        """ValueError naming the first bad rollout field (the rollout keywords of `make_agent`)."""
        if not (isinstance(rollout_depth, int) and rollout_depth >= 0):
            raise ValueError(f"PushProblem.rollout_depth must be an int >= 0, got {rollout_depth!r}")
        if rollout_policy not in ROLLOUT_POLICIES:
            raise ValueError(f"PushProblem.rollout_policy must be one of {ROLLOUT_POLICIES}, got {rollout_policy!r}")
        if not (isinstance(rollout_candidates, int) and rollout_candidates >= 1):
            raise ValueError(f"PushProblem.rollout_candidates must be an int >= 1, got {rollout_candidates!r}")
        if rollout_extra is not None and not (isinstance(rollout_extra, int) and rollout_extra >= 0):
            raise ValueError(f"PushProblem.rollout_extra must be None or an int >= 0, got {rollout_extra!r}")
        if leaf_value not in LEAF_VALUES:
            raise ValueError(f"PushProblem.leaf_value must be one of {LEAF_VALUES}, got {leaf_value!r}")
        if not (isinstance(leaf_speed, (int, float)) and not isinstance(leaf_speed, bool)
                and math.isfinite(leaf_speed) and leaf_speed > 0):
            raise ValueError(f"PushProblem.leaf_speed must be a number of metres per push > 0, got {leaf_speed!r}")
        if not isinstance(observed_start, bool):
            raise ValueError(f"PushProblem.observed_start must be true or false, got {observed_start!r}")
        if not isinstance(decoder_calibration, bool):
            raise ValueError(f"PushProblem.decoder_calibration must be true or false, got {decoder_calibration!r}")
        if not isinstance(fall_at_com, bool):
            raise ValueError(f"PushProblem.fall_at_com must be true or false, got {fall_at_com!r}")
        if not isinstance(resample_particles, bool):
            raise ValueError(f"PushProblem.resample_particles must be true or false, got {resample_particles!r}")
        if npt_latent not in NPT_LATENTS:
            raise ValueError(f"PushProblem.npt_latent must be one of {NPT_LATENTS}, got {npt_latent!r}")
        if rollout_draws not in ROLLOUT_DRAWS:
            raise ValueError(f"PushProblem.rollout_draws must be one of {ROLLOUT_DRAWS}, got {rollout_draws!r}")
        if not (isinstance(aimed_fraction, (int, float)) and not isinstance(aimed_fraction, bool)
                and 0.0 <= aimed_fraction <= 1.0):
            raise ValueError(f"PushProblem.aimed_fraction must be a number in [0, 1] (the share of sampled actions "
                             f"aimed at the goal), got {aimed_fraction!r}")
        if isinstance(npt_history, bool) or not isinstance(npt_history, int) or npt_history < 0:
            raise ValueError(f"PushProblem.npt_history must be an int >= 0 (history slots; 0: all), got {npt_history!r}")
        if rollout_model not in ROLLOUT_MODELS:
            raise ValueError(f"PushProblem.rollout_model must be one of {ROLLOUT_MODELS}, got {rollout_model!r}")
        if (isinstance(fall_margin, bool) or not isinstance(fall_margin, (int, float))
                or not 0.0 <= fall_margin < 0.1):
            raise ValueError(f"PushProblem.fall_margin must be a distance in [0, 0.1) m, got {fall_margin!r}")
        if not (isinstance(offset_fraction, (int, float)) and not isinstance(offset_fraction, bool)
                and 0.0 <= offset_fraction <= 1.0):
            raise ValueError(f"PushProblem.offset_fraction must be a number in [0, 1] (of the contacted face's reach), "
                             f"got {offset_fraction!r}")

    def reward(self, pose: jax.Array, support: jax.Array | None = None) -> jax.Array:
        """Eq. 1 at poses [..., 3] -> [...] (with a pose goal its orientation term, `Table.reward`).
        ``support`` [..., 2]: the world points whose leaving the table is the fall (a particle's
        COM, ``fall_at_com``); None: the block's centre, as Eq. 1."""
        kw = self._goal_yaw(pose)
        if support is None and self.fall_margin == 0:
            return self.table.reward(pose[..., :2], **kw)
        return self.table.reward(pose[..., :2], fallen=self._off_table(pose[..., :2], support), **kw)

    def terminal(self, pose: jax.Array, support: jax.Array | None = None) -> jax.Array:
        """[...] bool: off the table (the centre, or ``support`` [..., 2] as in `reward`) or in the
        goal (a pose goal: position and yaw), at poses [..., 3]."""
        xy = pose[..., :2]
        return self._off_table(xy, support) | self.table.in_goal(xy, **self._goal_yaw(pose))

    def _off_table(self, xy: jax.Array, support: jax.Array | None) -> jax.Array:
        """[...] bool: the simulated fall at centres xy [..., 2]: ``support`` [..., 2] off the table,
        else the centre, or with ``fall_margin`` any of 8 points that far around it."""
        if support is not None:
            return ~self.table.on_table(support)
        off = ~self.table.on_table(xy)
        if self.fall_margin == 0:
            return off
        a = jnp.arange(8, dtype=jnp.float32) * (TWO_PI / 8)
        ring = xy[..., None, :] + self.fall_margin * jnp.stack([jnp.cos(a), jnp.sin(a)], axis=-1)
        return off | jnp.any(~self.table.on_table(ring), axis=-1)

    def _goal_yaw(self, pose: jax.Array) -> dict:
        """What `Table.reward` and `Table.in_goal` read of poses [..., 3] besides the position:
        the yaw and the block's symmetry for a pose goal, nothing for Eq. 1's position goal."""
        return {"yaw": pose[..., 2], "symmetry": self.symmetry} if self.table.pose_goal else {}

    def random_angles(self, key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
        """World push angles uniform in [0, 2 pi)."""
        return jax.random.uniform(key, shape, jnp.float32, 0.0, TWO_PI)

    def offset_bound(self, rel: jax.Array) -> jax.Array:
        """The contacted face's reach [...] at relative angles ``rel`` [...]: `sim.push.offset_bound`
        of the block's half extents ``com_range``."""
        return offset_bound(jnp.asarray(self.com_range, jnp.float32), rel)

    def random_actions(self, key: jax.Array, yaw: jax.Array, shape: tuple[int, ...], outline=None,
                       xy: jax.Array | None = None) -> jax.Array:
        """World actions [*shape, A] for a block at yaw ``yaw`` (broadcast against ``shape``).

        A = 1: ``random_angles(key, (*shape, 1))``, the paper's draw, bit for bit. A = 2: (angle
        uniform in [0, 2 pi), offset uniform in [-f, f] x `offset_bound` (angle - yaw)) with f =
        ``offset_fraction``, angle and offset from two keys split from ``key``. ``outline``: a
        shape's observable properties [18] (`sim.shapes`, `npdpw.pushing.model_inputs.shape_outline`): the offset is then
        uniform in f times the footprint's extent [lo, hi] across the push about its middle
        (`offset_range`), which for a box is the same draw. ``xy`` [..., 2] (broadcast against
        ``shape``): the block's position, where ``aimed_fraction`` of 3-D actions are `aimed_actions`
        instead (None: all uniform).
        """
        if self.action_dim == 1:
            return self.random_angles(key, (*shape, 1))
        uniform = self.actions_from_draws(*self.action_draws(key, shape), yaw=yaw, outline=outline)
        if self.action_dim < 3 or self.aimed_fraction == 0.0 or xy is None:
            return uniform
        k_pick, k_aim = jax.random.split(jax.random.fold_in(key, 7))
        pick = jax.random.uniform(k_pick, shape) < self.aimed_fraction
        return jnp.where(pick[..., None], self.aimed_actions(k_aim, xy, yaw, shape, outline), uniform)

    def aim(self, xy: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(heading [...] of the way to the goal from positions xy [..., 2], the distance left [...]):
        down the geodesic distance's slope (central differences, 1 cm), straight at the goal within
        10 cm of it, where the 1 cm grid's slope is coarse."""
        h = 0.01
        gx = self.table.geodesic_distance(xy + jnp.array([h, 0.0])) - self.table.geodesic_distance(xy - jnp.array([h, 0.0]))
        gy = self.table.geodesic_distance(xy + jnp.array([0.0, h])) - self.table.geodesic_distance(xy - jnp.array([0.0, h]))
        to_goal = jnp.asarray(self.table.goal, jnp.float32) - xy
        d = jnp.sqrt(jnp.sum(to_goal * to_goal, axis=-1))
        near = d < 0.1
        heading = jnp.where(near, jnp.arctan2(to_goal[..., 1], to_goal[..., 0]), jnp.arctan2(-gy, -gx))
        return heading, jnp.where(near, d, self.table.geodesic_distance(xy))

    def aimed_actions(self, key: jax.Array, xy: jax.Array, yaw: jax.Array, shape: tuple[int, ...], outline=None
                      ) -> jax.Array:
        """3-D world actions [*shape, 3] aimed at the goal from positions xy [..., 2] at yaws [...]:
        the angle the way to the goal (`aim`) plus N(0, 0.35 rad), the offset as the uniform draw's
        (the line through a COM off the centroid must be in reach), the length the distance left
        times U(0.6, 1.4), clipped to ``length_range``."""
        k_a, k_u, k_l = jax.random.split(key, 3)
        heading, dist = self.aim(xy)
        angles = (heading + 0.35 * jax.random.normal(k_a, shape, jnp.float32)) % TWO_PI
        u = jax.random.uniform(k_u, shape, jnp.float32, -1.0, 1.0)
        lo, hi = self.length_range
        length = jnp.clip(dist * jax.random.uniform(k_l, shape, jnp.float32, 0.6, 1.4), lo, hi)
        v = (length - lo) / max(hi - lo, 1e-9)  # a one-length range: every v gives that length
        return self.actions_from_draws(angles, u, v, yaw=yaw, outline=outline)

    def action_draws(self, key: jax.Array, shape: tuple[int, ...]) -> tuple[jax.Array, ...]:
        """The random numbers of 2-D and 3-D `random_actions`: (angles uniform in [0, 2 pi), u
        uniform in [-1, 1]), each [*shape], from two keys split from ``key``; with 3-D actions also
        v uniform in [0, 1) (the length's) from a third key split from the second."""
        k_a, k_o = jax.random.split(key)
        draws = (self.random_angles(k_a, shape), jax.random.uniform(k_o, shape, jnp.float32, -1.0, 1.0))
        if self.action_dim == 3:
            draws += (jax.random.uniform(jax.random.fold_in(k_o, 1), shape, jnp.float32),)
        return draws

    def actions_from_draws(self, angles: jax.Array, u: jax.Array, v: jax.Array | None = None, *, yaw: jax.Array,
                           outline=None) -> jax.Array:
        """2-D or 3-D world actions [*shape, A] from `action_draws` at yaw ``yaw`` (`random_actions`):
        the offset from u, the length uniform in ``length_range`` from v (3-D)."""
        if outline is not None:
            lo, hi = offset_range(outline, angles - yaw)
            offsets = 0.5 * (lo + hi) + self.offset_fraction * u * 0.5 * (hi - lo)
        else:
            offsets = self.offset_fraction * u * self.offset_bound(angles - yaw)  # the bound has period pi: no wrap
        if self.action_dim == 2:
            return jnp.stack([angles, offsets], axis=-1)
        lo, hi = self.length_range
        return jnp.stack([angles, offsets, lo + v * (hi - lo)], axis=-1)

    def leaf(self, pose: jax.Array, hidden: jax.Array | None = None) -> jax.Array:
        """Cost-to-go heuristic V(pose) at poses [..., 3] -> [...] (0 with ``leaf_value`` "none").

        "learned" reads ``hidden`` [..., H] too: the COM of the particle (PFT-DPW) or the latent z
        (NPT-DPW) the rollout runs with (`npdpw.models.value`); the heuristics ignore it.

        The Eq. 1 return of a block that from here gains ``leaf_speed`` v per push towards the goal
        along the ``leaf_value`` distance g: n = max(g - goal radius, 0) / v pushes (continuous),
        V = GOAL gamma^max(n - 1, 0) - DIST sum_{k=1..n} gamma^(k-1) (g - v k). Eq. 1 stays the
        objective (every reward in the tree is Eq. 1); V only values the pushes after the horizon,
        so a pose across a hole is not near the goal (geodesic) and a fall forfeits the goal.
        With a pose goal (`Table.goal_yaw`) turning takes pushes too: the yaw error e (modulo the
        block's symmetry) closes at ``leaf_turn`` w per push, m = max(e - yaw tolerance, 0) / w,
        the goal comes after max(n, m) pushes, and the orientation term of the reward adds
        -DIST YAW_ARM sum_{k=1..m} gamma^(k-1) (e - w k). Tables without one keep the formula above.
        """
        if self.leaf_value == "none":
            return jnp.zeros(pose.shape[:-1], jnp.float32)
        if self.leaf_value == "learned":
            if hidden is None:
                raise ValueError("PushProblem.leaf_value 'learned' reads the rollout's hidden value (a COM or z); "
                                 "this planner has none to give (the tree planners npt, pft<N>, oracle, centred do)")
            return self.value_net(self.table, pose, self.heuristic(pose, "geodesic"), hidden).astype(jnp.float32)
        return self.heuristic(pose, self.leaf_value)

    def heuristic(self, pose: jax.Array, kind: str) -> jax.Array:
        """The hand-made cost-to-go [...] at poses [..., 3] over the ``kind`` distance ("geodesic"
        or "euclidean"), the formula `leaf` gives."""
        xy = pose[..., :2]
        g = self.table.geodesic_distance(xy) if kind == "geodesic" else self.table.goal_distance(xy)
        v, gamma = self.leaf_speed, self.discount
        n = jnp.maximum(g - self.table.goal_radius, 0.0) / v
        s0, s1 = _discounted_sums(n, gamma)
        if not self.table.pose_goal:
            goal = GOAL_REWARD * gamma ** jnp.maximum(n - 1.0, 0.0)
            return (goal - DISTANCE_WEIGHT * (g * s0 - v * s1)).astype(jnp.float32)
        # A pose goal: the yaw error e closes at leaf_turn w per push, alongside the position; the
        # goal waits for the slower of the two, and each pays its own Eq. 1 price on the way.
        e = yaw_error(pose[..., 2], self.table.goal_yaw, self.symmetry)
        w = self.leaf_turn
        m = jnp.maximum(e - self.table.yaw_tolerance, 0.0) / w
        t0, t1 = _discounted_sums(m, gamma)
        goal = GOAL_REWARD * gamma ** jnp.maximum(jnp.maximum(n, m) - 1.0, 0.0)
        return (goal - DISTANCE_WEIGHT * (g * s0 - v * s1) - DISTANCE_WEIGHT * YAW_ARM * (e * t0 - w * t1)).astype(jnp.float32)

    def greedy_score(self, ahead: jax.Array, support: jax.Array | None = None,
                     hidden: jax.Array | None = None) -> jax.Array:
        """What the greedy rollout policy maximises over candidate poses [..., 3] -> [...]: the
        Eq. 1 reward there, plus gamma `leaf` where the pose is not terminal (with a leaf value);
        ``support`` as in `reward`, ``hidden`` as in `leaf`."""
        score = self.reward(ahead, support)
        if self.leaf_value != "none":
            score = score + self.discount * jnp.where(self.terminal(ahead, support), 0.0, self.leaf(ahead, hidden))
        return score

    def rollout(self, key: jax.Array, pose: jax.Array, predict, steps=None, outline=None,
                hidden: jax.Array | None = None) -> jax.Array:
        """Discounted return of ``steps`` (scalar int <= ``rollout_depth``; None: all) pushes from
        ``pose`` [3] (one belief, no batch); it stops at a terminal pose, and where it stops short
        of one it adds gamma^pushes `leaf` (pose).

        ``predict(pose [3], actions) -> Gaussian(mean [K, 3], std [K, 3])`` gives the model's
        block-frame outcomes of K pushes from ``pose``: world angles [K] (``action_dim`` 1) or
        world actions [K, 2] (angle, offset; `random_actions` at the pose's yaw). The greedy policy
        picks the action whose mean outcome has the best Eq. 1 reward (plus gamma `leaf` with a
        leaf value), then samples that outcome. ``outline``: a shape's properties (`random_actions`).
        ``hidden``: the hidden value ``predict`` runs with, which a learned `leaf` reads.
        """
        live0 = ~self.terminal(pose)
        if self.rollout_depth == 0:
            return jnp.where(live0, self.leaf(pose, hidden), 0.0)
        k = self.rollout_candidates if self.rollout_policy == "greedy" else 1
        use_leaf = self.leaf_value != "none"

        batched = self.rollout_draws == "batched"

        def push_draws(xs, yaw, xy):
            """(candidate actions, outcome noise [3], push index) of one push at block yaw ``yaw``:
            this push's share of the draws made before the scan, or drawn from its own key."""
            if batched:
                draws, noise, i = xs
                acts = draws if self.action_dim == 1 else self.actions_from_draws(*draws, yaw=yaw, outline=outline)
                return acts, noise, i
            key, i = xs
            k_a, k_o = jax.random.split(key)
            acts = (self.random_angles(k_a, (k,)) if self.action_dim == 1
                    else self.random_actions(k_a, yaw, (k,), outline, xy=xy))
            return acts, jax.random.normal(k_o, (pnp_lib.OUTCOME_DIM,), jnp.float32), i

        def body(carry, xs):
            pose, ret, disc, live = carry
            acts, noise, i = push_draws(xs, pose[2], pose[:2])
            active = live if steps is None else live & (i < steps)
            g = predict(pose, acts)
            if k > 1:  # one-hot select (cheaper than a gather under vmap on CPU)
                score = self.greedy_score(compose(pose[None], g.mean), hidden=hidden)
                pick = jax.nn.one_hot(jnp.argmax(score), k, dtype=g.mean.dtype)
                mean, std = pick @ g.mean, pick @ g.std
            else:
                mean, std = g.mean[0], g.std[0]
            new = compose(pose, mean + std * noise)
            ret = ret + jnp.where(active, disc * self.reward(new), 0.0)
            live = jnp.where(active, ~self.terminal(new), live)
            pose = jnp.where(active, new, pose)
            disc = jnp.where(active, disc * self.discount, disc)
            return (pose, ret, disc, live), None

        init = (pose, jnp.zeros((), jnp.float32), jnp.ones((), jnp.float32), live0)
        n = self.rollout_depth
        if batched:
            k_a, k_o = jax.random.split(key)
            if self.action_dim == 1:
                draws = self.random_angles(k_a, (n, k))
            else:
                draws = jnp.stack(self.action_draws(k_a, (n, k)), axis=1)  # [n, A, k]
            xs = (draws, jax.random.normal(k_o, (n, 3), jnp.float32), jnp.arange(n))
        else:
            xs = (jax.random.split(key, n), jnp.arange(n))
        (end, ret, disc, live), _ = jax.lax.scan(body, init, xs, unroll=True)
        if use_leaf:  # where the rollout stopped short of a terminal pose: + gamma^pushes V(end)
            ret = ret + jnp.where(live, disc * self.leaf(end, hidden), 0.0)
        return ret


def _discounted_sums(n: jax.Array, gamma: float) -> tuple[jax.Array, jax.Array]:
    """(sum_{k=1..n} gamma^(k-1), sum_{k=1..n} k gamma^(k-1)) for continuous n [...] (the leaf
    value's closed forms)."""
    if gamma < 1.0:
        gn = gamma ** n
        s0 = (1.0 - gn) / (1.0 - gamma)
        s1 = (1.0 - (n + 1.0) * gn + n * gn * gamma) / (1.0 - gamma) ** 2
    else:
        s0, s1 = n, n * (n + 1.0) / 2.0
    return s0, s1


def offset_range(outline: jax.Array, rel: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(lo [...], hi [...]): the extent of a shape's outline (properties [18]: n, vertices, hz)
    across pushes at relative angles ``rel`` [...], along n = (-sin rel, cos rel) (jax
    `sim.shapes.offset_range`; padded vertices masked out)."""
    n_v = outline[0]
    verts = outline[1:1 + 2 * SHAPE_VERTICES].reshape(SHAPE_VERTICES, 2)
    mask = jnp.arange(SHAPE_VERTICES) < n_v
    proj = -jnp.sin(rel)[..., None] * verts[:, 0] + jnp.cos(rel)[..., None] * verts[:, 1]  # [..., V]
    lo = jnp.min(jnp.where(mask, proj, jnp.inf), axis=-1)
    hi = jnp.max(jnp.where(mask, proj, -jnp.inf), axis=-1)
    return lo, hi
