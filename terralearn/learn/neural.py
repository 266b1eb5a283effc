"""The paper's neural-network comparator (Section IV.C, Eqs. 17-20).

Two stages, both in the simulator (the paper: "the first learning stage is implemented
on the simulator"), before the network drives:

1. **Exploration and cost network.** Short random-walk episodes from random states near
   the track (:func:`explore`) record the features ``s`` (Eq. 18), the applied action
   ``a`` and the cost ``C`` (Eq. 19) of the *next* control period. A three-layer network
   ``f_hat(s, a) ~ C(s', )`` is fitted to them (Eq. 17; :func:`train_cost`).
2. **Distilled policy.** For every visited state the action that minimises ``f_hat`` over
   a grid of candidate actions is found (:func:`greedy_actions`); a second three-layer
   network ``g_hat(s) -> a`` is fitted to these pairs (Eq. 20; :func:`train_policy`).

``g_hat`` then drives as :class:`NetworkController` (``acted = 2`` in the trace). Where the
paper is silent or ambiguous (what ``rho`` is, ``k``, how the speed is commanded, the
episode design, network sizes) the choice is documented in ``docs/learner.md``, section
"The neural-network comparator".

Features (Eq. 18, extended): ``s = [varphi, d, rho, dV, sin psi, cos psi]`` with
``varphi`` the heading error to the nearest track tangent [rad], ``d`` the signed distance
to the track (positive left) [m], ``rho`` the bearing of the reference (look-ahead) point
from the body axis [rad], ``dV = V_d - V . b1`` [m/s] and the heading ``psi`` (its
relation to the fall line sets the gravity load). Cost (Eq. 19, extended):
``C = d^2 + k rho^2 + k_v dV^2``.
"""

from __future__ import annotations

import dataclasses
import io
import json
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float

from .._io import atomic_write, checked_header
from .._types import Action, Key
from ..control import Observation
from ..experiment.loop import closed_loop
from ..scenario import Scenario
from ..sensing import wrap_angle
from ..tracks import point_at

FEATURES = ("varphi", "d", "rho", "dV", "sin_psi", "cos_psi")
_FORMAT = "terralearn-network"
_VERSION = 1


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """Hyperparameters of the comparator (the paper gives none; ``docs/learner.md``).

    Attributes
    ----------
    rho_weight : ``k`` of Eq. 19 [m^2/rad^2].
    speed_weight : ``k_v``, weight of the speed term we add to Eq. 19 [s^2].
    episodes : random-walk episodes of stage 1.
    episode_steps : control periods per episode.
    burn_in : first periods of each episode not used (the estimator settles) .
    start_distance : half-width of the uniform start offset from the track [m].
    start_heading : half-width of the uniform start heading error [rad].
    start_speed : maximum start speed along the body [m/s] (uniform from 0).
    steer_step, wheel_rate_step : random-walk step std per period [rad], [rad/s].
    max_explore_wheel_rate : exploration wheel-rate range ``[0, this]`` [rad/s]; also the
        candidate range of stage 2.
    width : hidden width of both networks (three layers: two hidden, one output).
    train_steps, batch_size, learning_rate : Adam (optax) on the mean squared error.
    steer_candidates, wheel_rate_candidates : stage-2 candidate grid sizes.
    refine : stage-2 local refinement rounds (a finer grid around the best candidate).
    """

    rho_weight: float = 0.05
    speed_weight: float = 1.0
    preview: float = 0.0
    episodes: int = 256
    episode_steps: int = 24
    burn_in: int = 4
    start_distance: float = 0.4
    start_heading: float = 0.6
    start_speed: float = 0.35
    steer_step: float = 0.12
    wheel_rate_step: float = 0.6
    max_explore_wheel_rate: float = 5.0
    horizon: int = 1
    width: int = 64
    train_steps: int = 4000
    batch_size: int = 512
    learning_rate: float = 3e-3
    steer_candidates: int = 21
    wheel_rate_candidates: int = 21
    refine: int = 2

    def __post_init__(self):
        for name in ("episodes", "episode_steps", "horizon", "width", "train_steps", "batch_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.burn_in < self.episode_steps - 1:
            raise ValueError(f"burn_in: must be in [0, episode_steps - 1), got {self.burn_in}")
        for name in ("steer_candidates", "wheel_rate_candidates"):
            if int(getattr(self, name)) < 2:
                raise ValueError(f"{name}: must be >= 2, got {getattr(self, name)}")
        for name in ("rho_weight", "speed_weight", "max_explore_wheel_rate", "learning_rate"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")


def features(observation: Observation) -> Float[Array, "6"]:
    """Eq. 18 (extended) from an observation: ``[varphi, d, rho, dV, sin psi, cos psi]``."""
    psi = observation.state[4]
    return jnp.stack(
        [
            observation.heading_error,
            observation.distance,
            wrap_angle(observation.alpha - observation.reference_bearing),
            observation.speed_error,
            jnp.sin(psi),
            jnp.cos(psi),
        ]
    )


def cost(config: NetworkConfig, s: Float[Array, "... 6"]) -> Float[Array, "..."]:
    """Eq. 19 (extended): ``d^2 + k rho^2 + k_v dV^2``."""
    previewed = s[..., 1] + config.preview * jnp.sin(s[..., 0])
    return previewed**2 + config.rho_weight * s[..., 2] ** 2 + config.speed_weight * s[..., 3] ** 2


# ---------------------------------------------------------------- networks


class Normaliser(eqx.Module):
    """Affine input scaling fitted on the training data (``(x - mean) / scale``)."""

    mean: Array
    scale: Array

    @classmethod
    def fit(cls, x) -> Normaliser:
        x = jnp.asarray(x)
        return cls(mean=x.mean(axis=0), scale=jnp.maximum(x.std(axis=0), 1e-6))

    @classmethod
    def identity(cls, size: int) -> Normaliser:
        return cls(mean=jnp.zeros(size), scale=jnp.ones(size))

    def __call__(self, x):
        return (x - self.mean) / self.scale


class CostNetwork(eqx.Module):
    """``f_hat(s, a) ~ C`` (Eq. 17) over the next ``horizon`` periods, action held.

    A three-layer MLP (tanh) learns the one-period change of the features,
    ``s' - s ~ scale * mlp((s, a))``; ``f_hat`` rolls it ``horizon`` periods with ``a``
    held and averages Eq. 19 over the predicted features. Learning the change rather than
    ``C`` itself keeps the effect of the action (a few per cent of ``C``) above the
    network's error (``docs/learner.md``)."""

    mlp: eqx.nn.MLP
    inputs: Normaliser
    output_scale: Array
    config: NetworkConfig = eqx.field(static=True)

    def __init__(
        self, key: Key, config: NetworkConfig, inputs: Normaliser | None = None, output_scale=None
    ):
        size = len(FEATURES)
        self.mlp = eqx.nn.MLP(
            size + 2, size, config.width, depth=2, activation=jax.nn.tanh, key=key
        )
        self.inputs = inputs if inputs is not None else Normaliser.identity(size + 2)
        self.output_scale = jnp.ones(size) if output_scale is None else jnp.asarray(output_scale)
        self.config = config

    def next_features(self, s, a):
        """Predicted features one period later."""
        return s + self.output_scale * self.mlp(self.inputs(jnp.concatenate([s, a])))

    def __call__(self, s, a):
        def body(s, _):
            s_next = self.next_features(s, a)
            return s_next, cost(self.config, s_next)

        _, costs = jax.lax.scan(body, s, None, length=self.config.horizon)
        return jnp.mean(costs)


def feature_change(s, s_next):
    """``s_next - s`` with the angle features wrapped onto ``(-pi, pi]``."""
    change = s_next - s
    return (
        change.at[..., 0].set(wrap_angle(change[..., 0])).at[..., 2].set(wrap_angle(change[..., 2]))
    )


class PolicyNetwork(eqx.Module):
    """``g_hat(s) -> a`` (Eq. 20): a three-layer MLP whose output is squashed (tanh) into
    the action box ``[-max_steer, max_steer] x [0, max_wheel_rate]``."""

    mlp: eqx.nn.MLP
    inputs: Normaliser
    low: Array
    high: Array

    def __init__(self, key: Key, width: int, low, high, inputs: Normaliser | None = None):
        self.mlp = eqx.nn.MLP(len(FEATURES), 2, width, depth=2, activation=jax.nn.tanh, key=key)
        self.inputs = inputs if inputs is not None else Normaliser.identity(len(FEATURES))
        self.low = jnp.asarray(low, float)
        self.high = jnp.asarray(high, float)

    def __call__(self, s) -> Action:
        u = jnp.tanh(self.mlp(self.inputs(s)))
        return self.low + 0.5 * (u + 1.0) * (self.high - self.low)


# ---------------------------------------------------------------- stage 1: exploration


class _WalkState(eqx.Module):
    key: Key
    action: Action


class ExploreInfo(eqx.Module):
    acted: Array
    features: Array


class RandomWalkController(eqx.Module):
    """Stage-1 exploration: each action component does a Gaussian random walk, reflected
    at the bounds ``[-max_steer, max_steer]`` and ``[0, max_explore_wheel_rate]``."""

    step_std: Array
    low: Array
    high: Array

    def init(self, key: Key, observation: Observation):
        del observation
        key_start, key_walk = jax.random.split(key)
        start = self.low + jax.random.uniform(key_start, (2,)) * (self.high - self.low)
        return _WalkState(key=key_walk, action=start)

    def step(self, state: _WalkState, observation: Observation, time):
        del time
        key, key_step = jax.random.split(state.key)
        proposal = state.action + self.step_std * jax.random.normal(key_step, (2,))
        span = self.high - self.low
        folded = jnp.mod(proposal - self.low, 2 * span)  # reflection at both bounds
        action = self.low + jnp.where(folded > span, 2 * span - folded, folded)
        info = ExploreInfo(acted=jnp.int32(3), features=features(observation))
        return _WalkState(key=key, action=action), action, info


class Dataset(eqx.Module):
    """Stage-1 transitions: features ``s`` (N, 6), applied action ``a`` (N, 2), cost of
    the next period ``c`` (N,) and the next features ``s_next`` (N, 6)."""

    s: Array
    a: Array
    c: Array
    s_next: Array

    @property
    def size(self) -> int:
        return int(self.c.shape[0])


def _action_box(scenario: Scenario, config: NetworkConfig):
    max_steer = jnp.asarray(scenario.vehicle.max_steer, float)
    low = jnp.stack([-max_steer, jnp.zeros(())])
    high = jnp.stack([max_steer, jnp.asarray(config.max_explore_wheel_rate, float)])
    return low, high


def _random_start(key: Key, scenario: Scenario, config: NetworkConfig):
    """A random true state near the track: uniform arc, offset, heading error, speed."""
    key_arc, key_d, key_psi, key_v = jax.random.split(key, 4)
    track = scenario.track
    arc = jax.random.uniform(key_arc) * track.length
    point, tangent = point_at(track, arc)
    normal = jnp.stack([-tangent[1], tangent[0]])
    offset = config.start_distance * jax.random.uniform(key_d, minval=-1.0, maxval=1.0)
    heading = jnp.arctan2(tangent[1], tangent[0]) + config.start_heading * jax.random.uniform(
        key_psi, minval=-1.0, maxval=1.0
    )
    speed = config.start_speed * jax.random.uniform(key_v)
    position = point + offset * normal
    velocity = speed * jnp.stack([jnp.cos(heading), jnp.sin(heading)])
    return jnp.concatenate([position, velocity, jnp.stack([heading, jnp.zeros(())])])


@eqx.filter_jit
def _explore(scenario: Scenario, config: NetworkConfig, key: Key, episodes: int, steps: int):
    low, high = _action_box(scenario, config)
    walk = RandomWalkController(
        step_std=jnp.array([config.steer_step, config.wheel_rate_step]), low=low, high=high
    )

    def episode(key):
        key_start, key_run = jax.random.split(key)
        world = eqx.tree_at(lambda s: s.start, scenario, _random_start(key_start, scenario, config))
        trace, _, _ = closed_loop(world, walk, key_run, jnp.inf, steps)
        return trace.controller.features, trace.action, trace.truth

    return jax.vmap(episode)(jax.random.split(key, episodes))


def explore(key: Key, scenario: Scenario, config: NetworkConfig) -> Dataset:
    """Stage 1: ``config.episodes`` random-walk episodes in the simulator (vmapped).

    Each episode starts from :func:`_random_start`, runs the full closed loop (truth,
    noise, estimator) for ``config.episode_steps`` periods, and yields the transitions
    ``(s_k, a_k, C(s_{k+1}))`` for ``k >= burn_in`` computed from the state estimates, as
    a rover would compute them. Non-finite transitions are dropped."""
    feats, actions, _ = _explore(scenario, config, key, config.episodes, config.episode_steps)
    s = feats[:, config.burn_in : -1]
    s_next = feats[:, config.burn_in + 1 :]
    a = actions[:, config.burn_in : -1]
    s, a, s_next = (x.reshape(-1, x.shape[-1]) for x in (s, a, s_next))
    c = cost(config, s_next)
    finite = np.asarray(
        jnp.isfinite(c) & jnp.all(jnp.isfinite(s), axis=1) & jnp.all(jnp.isfinite(a), axis=1)
    )
    return Dataset(s=s[finite], a=a[finite], c=c[finite], s_next=s_next[finite])


def exploration_time(scenario: Scenario, config: NetworkConfig) -> float:
    """Simulated time of stage 1 [s] (the comparator's convergence time, as in Table 6)."""
    return config.episodes * config.episode_steps * float(scenario.dt)


# ---------------------------------------------------------------- training


def _fit(key: Key, model, loss_fn, data: tuple, config: NetworkConfig):
    """Minibatch Adam (optax) on ``loss_fn(model, *batch)``; deterministic for ``key``."""
    n = data[0].shape[0]
    batch = min(config.batch_size, n)
    schedule = optax.cosine_decay_schedule(config.learning_rate, config.train_steps, alpha=0.05)
    optimiser = optax.adam(schedule)
    params, static = eqx.partition(model, eqx.is_inexact_array)
    opt_state = optimiser.init(params)

    def step(carry, key):
        params, opt_state = carry
        index = jax.random.randint(key, (batch,), 0, n)
        batch_data = tuple(x[index] for x in data)

        def loss(p):
            return loss_fn(eqx.combine(p, static), *batch_data)

        value, grads = jax.value_and_grad(loss)(params)
        updates, opt_state = optimiser.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), value

    @jax.jit
    def run(params, opt_state, keys):
        return jax.lax.scan(step, (params, opt_state), keys)

    (params, _), losses = run(params, opt_state, jax.random.split(key, config.train_steps))
    return eqx.combine(params, static), np.asarray(losses)


def _frozen_inputs(model):
    """Stop gradients into the normalisers (they are fitted, not trained)."""
    return eqx.tree_at(lambda m: m.inputs, model, jax.tree.map(jax.lax.stop_gradient, model.inputs))


def cost_loss(network: CostNetwork, s, a, s_next):
    network = _frozen_inputs(network)
    predicted = jax.vmap(network.next_features)(s, a)
    return jnp.mean(
        (feature_change(s, predicted) - feature_change(s, s_next)) ** 2 / network.output_scale**2
    )


def train_cost(key: Key, data: Dataset, config: NetworkConfig) -> tuple[CostNetwork, np.ndarray]:
    """Fit ``f_hat`` (Eq. 17) to the stage-1 transitions; returns it and the losses."""
    key_init, key_fit = jax.random.split(key)
    inputs = Normaliser.fit(jnp.concatenate([data.s, data.a], axis=1))
    scale = jnp.maximum(jnp.std(feature_change(data.s, data.s_next), axis=0), 1e-6)
    network = CostNetwork(key_init, config, inputs, output_scale=scale)
    return _fit(key_fit, network, cost_loss, (data.s, data.a, data.s_next), config)


def candidate_grid(low, high, config: NetworkConfig) -> Float[Array, "N 2"]:
    steer = jnp.linspace(low[0], high[0], config.steer_candidates)
    rate = jnp.linspace(low[1], high[1], config.wheel_rate_candidates)
    return jnp.stack(jnp.meshgrid(steer, rate, indexing="ij"), axis=-1).reshape(-1, 2)


@eqx.filter_jit
def greedy_actions(network: CostNetwork, states, low, high, config: NetworkConfig):
    """Stage 2: ``argmin_a f_hat(s, a)`` for each state over the candidate grid, then
    ``config.refine`` rounds of a grid of the same size, half as wide, around the best."""
    base = candidate_grid(low, high, config)
    unit = (base - low) / (high - low) - 0.5  # in [-0.5, 0.5]^2

    def one(s):
        values = jax.vmap(lambda a: network(s, a))(base)
        best = base[jnp.argmin(values)]
        span = high - low
        for _ in range(config.refine):
            span = 0.5 * span
            candidates = jnp.clip(best + unit * span, low, high)
            values = jax.vmap(lambda a: network(s, a))(candidates)
            best = candidates[jnp.argmin(values)]
        return best

    return jax.lax.map(one, states, batch_size=256)


def policy_loss(network: PolicyNetwork, s, target):
    network = _frozen_inputs(network)
    scale = network.high - network.low
    return jnp.mean(((jax.vmap(network)(s) - target) / scale) ** 2)


def train_policy(
    key: Key, states, targets, low, high, config: NetworkConfig
) -> tuple[PolicyNetwork, np.ndarray]:
    """Fit ``g_hat`` (Eq. 20) to the stage-2 pairs; returns the network and the losses."""
    key_init, key_fit = jax.random.split(key)
    network = PolicyNetwork(key_init, config.width, low, high, Normaliser.fit(states))
    return _fit(key_fit, network, policy_loss, (states, targets), config)


# ---------------------------------------------------------------- the comparator


class NetworkComparator(eqx.Module):
    """Both trained networks and the configuration that made them."""

    cost_network: CostNetwork
    policy_network: PolicyNetwork
    config: NetworkConfig = eqx.field(static=True)
    exploration_time_s: float = eqx.field(static=True, default=0.0)
    samples: int = eqx.field(static=True, default=0)

    def controller(self) -> NetworkController:
        return NetworkController(self.policy_network)


class NetworkInfo(eqx.Module):
    acted: Array


class NetworkController(eqx.Module):
    """``g_hat`` as a closed-loop controller (stateless; ``acted = 2``)."""

    network: PolicyNetwork

    def init(self, key: Key, observation: Observation):
        del key, observation
        return ()

    def step(self, state, observation: Observation, time):
        del time
        return state, self.network(features(observation)), NetworkInfo(jnp.int32(2))


def train(
    key: Key, scenario: Scenario, config: NetworkConfig | None = None
) -> tuple[NetworkComparator, dict]:
    """Both stages on ``scenario``; returns the comparator and diagnostics (losses,
    held-out errors, sizes)."""
    config = config or NetworkConfig()
    key_explore, key_fit = jax.random.split(key)
    return fit(key_fit, scenario, explore(key_explore, scenario, config), config)


def fit(
    key: Key, scenario: Scenario, data: Dataset, config: NetworkConfig
) -> tuple[NetworkComparator, dict]:
    """Train both networks on stage-1 ``data`` (10% held out to check the cost network;
    the policy is distilled on every visited state)."""
    key_split, key_cost, key_policy = jax.random.split(key, 3)
    order = np.asarray(jax.random.permutation(key_split, data.size))
    held = order[: data.size // 10]
    fit = order[data.size // 10 :]
    train_data = jax.tree.map(lambda x: x[fit], data)
    test_data = jax.tree.map(lambda x: x[held], data)
    cost_network, cost_losses = train_cost(key_cost, train_data, config)
    low, high = _action_box(scenario, config)
    targets = greedy_actions(cost_network, data.s, low, high, config)
    policy_network, policy_losses = train_policy(key_policy, data.s, targets, low, high, config)
    predicted = cost(config, jax.vmap(cost_network.next_features)(test_data.s, test_data.a))
    diagnostics = {
        "samples": data.size,
        "cost_mse_held_out": float(jnp.mean((predicted - test_data.c) ** 2)),
        "cost_var_held_out": float(jnp.var(test_data.c)),
        "cost_loss_final": float(cost_losses[-100:].mean()),
        "policy_loss_final": float(policy_losses[-100:].mean()),
    }
    comparator = NetworkComparator(
        cost_network=cost_network,
        policy_network=policy_network,
        config=config,
        exploration_time_s=exploration_time(scenario, config),
        samples=data.size,
    )
    return comparator, diagnostics


# ---------------------------------------------------------------- save / load


def _skeleton(header: dict) -> NetworkComparator:
    config = NetworkConfig(**header["config"])
    key_cost, key_policy = jax.random.split(jax.random.key(0))
    zeros = jnp.zeros(2)
    return NetworkComparator(
        cost_network=CostNetwork(key_cost, config),
        policy_network=PolicyNetwork(key_policy, config.width, zeros, zeros),
        config=config,
        exploration_time_s=float(header["exploration_time_s"]),
        samples=int(header["samples"]),
    )


def save(path: str | Path, comparator: NetworkComparator, metadata: dict | None = None) -> None:
    """Write the comparator to ``path`` atomically: one JSON header line (format, config,
    ``metadata``), then the network weights (equinox serialisation)."""
    header = {
        "format": _FORMAT,
        "version": _VERSION,
        "config": dataclasses.asdict(comparator.config),
        "exploration_time_s": comparator.exploration_time_s,
        "samples": comparator.samples,
        "metadata": metadata or {},
    }
    buffer = io.BytesIO()
    buffer.write((json.dumps(header) + "\n").encode())
    eqx.tree_serialise_leaves(buffer, comparator)
    atomic_write(path, buffer.getvalue())


def read_header(path: str | Path) -> dict:
    """The JSON header of a saved comparator; ``ValueError`` if it is not one."""
    with open(path, "rb") as f:
        line = f.readline()
    try:
        header = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise ValueError(f"{path}: not a terralearn network file") from None
    return checked_header(path, header, _FORMAT, _VERSION, "terralearn network file")


def load(path: str | Path) -> NetworkComparator:
    """Read a comparator written by :func:`save`."""
    header = read_header(path)
    with open(path, "rb") as f:
        f.readline()
        try:
            return eqx.tree_deserialise_leaves(f, _skeleton(header))
        except Exception as error:  # truncated or mismatched file
            raise ValueError(f"{path}: corrupt network file ({type(error).__name__})") from None
