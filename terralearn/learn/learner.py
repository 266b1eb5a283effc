"""The co-evolving learner (paper Sections III.A-B, IV.B; Eqs. 1-16; Table 2).

One learner step per control period:

1. push the new state estimate into fixed-size histories (memory never grows);
2. evaluate the dynamics population on the recorded transitions (Eq. 4, or the
   evidence window) and rank it;
3. update the learner's model-based velocities and the accumulated information about
   every coefficient (intervals, identifiability);
4. evaluate the control population by rolling the learned model ``n`` steps ahead
   under each candidate's policy (Eq. 7), and the baseline beside them, and rank it;
5. decide who acts: the learned policy once the smoothed prediction and tracking errors
   are below their thresholds, the baseline before that and whenever the model stops
   predicting, or the rover is off the track and the baseline is predicted to track
   better (``fallback_rule``);
6. breed the next generation of both populations (``Population.ask``), injecting a
   uniform random dynamics member and the least-squares inverse-model policy.

Every step is a pure function of ``(state, observation, time)``; the same function
runs once per control period from Python (:class:`OnlineLearner`) and inside the
compiled closed loop (``terralearn.experiment``). Design notes: ``docs/learner.md``.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .. import sensing
from .._batching import row_vmap
from .._packing import PackedTree
from .._types import Key
from ..control import BaselineParams, Observation, baseline_policy, observe, takes
from ..dynamics import MoreauStepper
from ..scenario import Scenario
from ..tracks import Track
from . import checkpoint, operators
from . import fitness as fit
from .models import FrictionModel, ModelContext
from .policies import GainPolicy
from .population import Population, PopulationState

BASELINE, LEARNED = 0, 1


class LearnerConfig(eqx.Module):
    """Learner settings (Table 2 where the paper gives them; ``docs/learner.md``).

    Attributes
    ----------
    dynamics_size, control_size : population sizes (Table 2: 8, 8; the default control
        population is 32, which keeps the learned policy in control far more reliably at
        the same rollout cost as 8 candidates from 4 start states, ``docs/learner.md``
        section 7; :meth:`paper` keeps 8).
    elite : ``C_f`` survivors (Table 2: 3). crossover_rate: ``C_r`` (0.67).
    dynamics_mutation_scale, control_mutation_scale : each child's mutation standard
        deviation as a multiple of the elite's spread per gene (the paper gives no mutation
        size): 1 for the dynamics population, whose search the challengers of section 4
        carry, and 2 for the control population, whose elite otherwise contract before the
        gains settle (``docs/learner.md`` sections 2 and 7).
    dynamics_step_adaptation, control_step_adaptation : damping of the one-fifth success
        rule on each population's mutation step (``Population.step_adaptation``; 0, the
        default, turns it off). Off in both: at 2 in the dynamics population it made the
        learner's identification worse, as the wider mutation did (``docs/learner.md``
        section 7); a population used alone on a fixed objective needs it
        (``benchmarks/identification.py``).
    dynamics_horizon : ``m``, steps propagated for Eq. 4 in the paper mode (1).
    control_horizon : ``n``, steps rolled ahead for Eq. 7 (Table 2: 2; default 5, which
        tracks better, see ``docs/learner.md``; :meth:`paper` keeps 2).
    fitness : ``"window"`` (evidence over the last ``window`` transitions, default) or
        ``"paper"`` (Eq. 4 literally, from the estimate ``m`` steps back).
    window : ``W`` transitions in the window fitness.
    inverse_window : ``h`` steps for the inverse model (Eqs. 8-10); not in the paper.
    inject_estimate : also inject the accumulated-evidence estimate into the dynamics
        population (an extension; ``C_n`` becomes 2).
    state_weights : ``w_s`` (Table 2), on ``[x, y, vx, vy, psi, omega]``.
    tracking_weights : ``w_r`` (Table 2, first three entries), on ``[x, y, V . b1]``.
    gain_weights : ``w_K`` (Table 2, first six of its seven entries), one per gain of the
        policy.
    smoothing_time : time constant of the smoothed errors [s].
    switch_prediction_error, switch_tracking_error : the learned policy takes over when
        both smoothed errors are below these [m].
    fallback_prediction_error, fallback_distance : the baseline takes back control when
        the smoothed prediction error or the current estimated distance to the track
        exceed these [m].
    fallback_rule : ``"compare"`` (default, ``docs/learner.md`` section 6): the model also
        rolls the baseline over the control horizon from the same state; the distance
        threshold hands control to the baseline only when the baseline is predicted to track
        better, and after the first switch the learned policy takes back control whenever it
        is predicted to track better than the baseline (the prediction-error conditions
        unchanged). ``"threshold"``: the two thresholds alone (:meth:`paper`).
    min_learning_time : no switch before this much driving [s] (60: the baseline's wheel-rate
        jumps excite the friction that the smoother learned policy no longer does).
    probe_after, probe_time, change_steps : probing, an option for ground that may change
        (``probe_after = 0``: off, the default; ``docs/learner.md`` section 16). While the
        learned policy acts, a coefficient reported identifiable at some step of this drive
        (now, or before its located evidence started again) that no step has located for
        ``probe_after`` [s] (the learned policy keeps the wheels from slipping, and then the
        motion does not depend on the friction) hands the wheels to the baseline for
        ``probe_time`` [s], whose wheel-rate steps (Eq. 11) make them slip, so that the data
        show the ground under them now; at most one probe per ``probe_after``. With it,
        ``change_steps`` located steps in a row that the located estimate predicts outside
        the innovation gate (a ground other than the one its evidence was gathered on)
        restart the located evidence from the next one. Both rest on the range test
        (without it every step counts as located, and nothing is probed). Static: a learner
        with probing off is compiled without it.
    excitation : amplitude [rad/s] of a period-two square wave added to the baseline's
        wheel-rate command while the baseline acts (before the switch, in a fallback, in a
        probe), an option for a rover whose state estimate is good enough that Eq. 11
        settles (0: off, the default; static, a learner without it is compiled without it).
        Fed the estimator's speed, Eq. 11 alternates by itself from period to period, and
        that alternation makes the wheels slip, which is what the friction is identified
        from; fed a speed as good as the truth it settles, the wheels roll, and nothing is
        located before the learned policy acts (``benchmarks/excitation.py``,
        ``docs/learner.md`` section 4).
    stall_time, stall_speed : the stall fallback, an option (docs/learner.md section 6).
        The forward speed ``V . b1`` is smoothed with time constant ``stall_time`` [s]; when
        the learned policy acts and the smoothed speed falls below ``stall_speed`` times the
        desired speed (0.25), the rover is parked: the baseline drives for ``stall_time``
        and the smoothing restarts from the desired speed. A policy judged over a 1 s
        horizon can prefer standing still to a move that would slide (on the 30 deg,
        ``mu_s = 0.4`` terrain two of ten seeds stood for 400-500 s). 0 (the default)
        disables it: measured at 5 s on that terrain J fell (ratio 0.36 against 0.45), but
        the baseline's drives out of those spots went farther off the track than the stops
        (1.27 against 0.49 m at worst, medians over ten seeds).
    identifiable_rel_width : a coefficient is identifiable when its 95% interval's
        half-width is at most this fraction of its value.
    interval_floor : the smallest half-width of a reported 95% interval, as a fraction of the
        coefficient's value (0.005). The residual statistics see the noise of the predicted
        poses but not the error that the estimated start states put into the regression
        (errors in variables): on a sweep of eight terrains (``terralearn sweep``) the
        identifiable coefficients ended 0.07% off the truth (median, 0.44% at the 95th
        percentile), and on one terrain intervals of +-0.16% and +-0.22% (medians) missed the
        truth on 7 of 16 seeds for both coefficients (``docs/sweep.md``). 0 reports the
        statistics alone.
    evidence_forgetting : per-step forgetting factor of the accumulated evidence (0.995:
        a memory of about 40 s), so that early linearisations far from the truth fade;
        gated by excitation (the evidence fades only as fast as new information arrives).
    evidence_unexcited_rate : the forgetting rate, as a fraction of ``1 - evidence_forgetting``,
        on a step that carries no information (0.1: a memory of about 400 s; 1: plain
        exponential forgetting, as before the gate; 0: what is known is kept forever).
    score_correlation : correlation per step of the exponential kernel in the robust
        (sandwich) covariance of the evidence estimate (0.7); the reported standard error is
        the larger of the model-based and the robust one, and the interval's degrees of
        freedom count the located steps under the same kernel (:func:`effective_count`;
        docs/learner.md section 4).
    conflict_ratio : the accumulated evidence is discarded when the recent window alone
        prefers another member by far: its whitened window error below this fraction of the
        fittest member's (0.25; 0 disables; window fitness only). A Gauss-Newton quadratic
        made from linearisations far from the truth can pin the population to a wrong
        coefficient with a narrow interval (docs/learner.md section 4).
    challengers : window fitness only: this many fixed coefficient vectors spread over the
        bounds (a Halton set, denser near the lower bounds) whose predictions carry their own
        velocities from step to step, beside the GA's best doing the same; when one of them
        predicts the poses far better (smoothed whitened error under ``conflict_ratio`` times
        the best's), the stored model-based velocities and the GA's best are caught in each
        other's error (docs/learner.md section 4): the velocities are replaced by that
        challenger's, it is injected into the population and the evidence is discarded.
        0 disables.
    line_challengers : window fitness only: this many more challengers per coefficient
        (15), on the lines through the GA's best: coefficient ``d`` set to
        ``lower + (upper - lower) r^l`` for ``l = 0 .. L - 1``, a geometric ladder over a
        factor ``2^7`` towards the lower bound (``r = 2^(-7 / (L - 1))``; on ``[0, 20]``:
        20 down to 0.16 in steps of 2^0.5), the other coefficients the best's. A stick/slip
        coefficient is a hinge, flat wherever the model sticks, so a GA whose best sticks
        where the rover slides sees no gradient towards the truth; a challenger on the line
        below the sticking threshold predicts the slides and springs the trap or, better but
        not four times better, is injected (``line_ratio``; docs/learner.md section 4).
        0 disables.
    line_ratio : the line challenger with the lowest smoothed error is the generation's new
        dynamics member, in place of the uniformly random one, while its error is under this
        fraction of the GA best's (0.9). Near a sticking threshold the error falls steeply
        from one level of the ladder to the next, so the levels next to the truth are
        better than the best without being ``conflict_ratio`` times better: injected, the GA
        refines them where a trap would never spring. Where two coefficients are coupled
        (every model that sticks where the rover slides is about equally wrong), the level
        that leads out of the plateau beats the best by only 3-7% (docs/learner.md
        section 4).
    neighbour_challengers : window fitness only: 2 (3^D - 1) more challengers, the GA
        best's joint neighbours at factors ``2^(+-1/2)`` and ``2^(+-1/8)`` (and 1) from the
        lower bound in every coefficient, the same candidates for the nudge as the lines': a
        pattern search across valleys that couple the coefficients, where a line through the
        best finds nothing better (docs/learner.md section 4). False disables.
    range_test : window fitness (default): report a coefficient from the steps that locate it
        from both sides only, where scaling it by ``range_factor`` up and down (from the
        linearisation point) each worsen the step's whitened squared prediction error by at
        least ``range_margin``; the search keeps the evidence of every step. A stick/slip
        coefficient is a hinge: where the truth sticks, any value above the sticking
        threshold predicts the same, and a model below it slips where the truth does not;
        the local curvature there is one-sided and, added to the evidence as a quadratic,
        gives a narrow interval at the threshold instead of the truth's lower bound
        (docs/learner.md section 4).
    innovation_gate : with ``range_test``: Huber's threshold ``k`` on the normalised
        innovation of each located step (3; ``inf`` disables). A step whose residual, predicted
        at the located estimate so far, lies more than ``k`` of its predicted standard
        deviations out is added with the weight ``k / |z|`` instead of 1 (``docs/learner.md``
        section 4): on one sweep run a single step, linearised at a GA best 10% low, moved an
        identifiable ``mu_w`` 9% off the truth (``docs/sweep.md``).
    innovation_move_bound : with ``range_test``: the largest move ``b`` of the located
        estimate that one step may make, in the located estimate's standard deviations before
        the step (3; 0 disables). Huber's weight bounds a step's residual, not its move: a
        step far more informative than the evidence so far still moves the estimate by about
        ``|z|`` of its standard deviations, and on a sweep run a few such steps left an
        identifiable ``mu_w`` 6% off the truth. The step's weights are scaled so that its move
        is at most ``b`` (``docs/learner.md`` section 4).
    evidence_weight : weight of the accumulated evidence (its Gauss-Newton quadratic)
        beside the window errors in the window fitness.
    generations_per_step : GA generations per control period (1, the paper's); further
        generations re-evaluate both populations on the same data.
    control_substeps : substeps of the model's stepper inside the control fitness (the
        tracking error over ``n`` periods needs far less resolution than the friction
        identification); its other settings (sweeps, pose update) are the model's.
    model_substeps, model_sweeps : substeps per control period and Gauss-Seidel sweeps of
        the learner's model where > 0; 0: the truth's (the scenario's stepper, or the
        ``model_stepper`` given to :meth:`Learner.for_scenario`). ``model_sweeps="auto"``
        (the default): :data:`AUTO_MODEL_SWEEPS` (2, or the truth's where fewer) for a model
        whose coefficients act on separate contacts (no ``contact_groups``, as
        :class:`~terralearn.learn.FrictionModel`); the truth's for one whose coefficients
        share contacts (:class:`~terralearn.learn.ViscousCoulombModel`). Measured
        (``docs/learner.md`` section 12, twenty-ninth round): against a truth integrated 16
        times finer, least squares puts ``mu_w`` as near the truth with 2 sweeps as with 4,
        and a batch of learners runs in 0.87-0.89x the time per rover-period (1.2x the rate
        of a sweep of complete runs); the separated model's viscous and Coulomb
        parts trade the sweeps' error between them (its one-lap 95% intervals held the truth
        115 times of 128 with 2 sweeps, 125 with 4). A rover's learner runs its own numerics;
        in the simulator, a truth integrated more finely than the model is what a rover's
        continuous motion is to it (``docs/learner.md`` section 4).
    control_starts : the control fitness averages over this many recent start states
        (1: the paper's and the default, from the current state only).
    gain_smoothing_time : time constant [s] of a first-order filter between the control
        population's best gains and the gains that act (0: the best acts, the paper's).
    evidence_center : where each step's evidence is linearised (its probes' centre):
        ``"best"``, the GA's best member; ``"located"``, the located estimate for every
        coefficient whose located solution lies inside the bounds and rests on more than
        ``D`` located steps, the GA's best for the others (recursive Gauss-Newton); ``"auto"``
        (the default), ``"located"`` for a model whose coefficients share contacts (its
        ``contact_groups``, as :class:`~terralearn.learn.ViscousCoulombModel`'s), ``"best"``
        otherwise. Linearised at a GA best that wanders along a valley of two coupled
        coefficients, the evidence was biased: 95% intervals held the truth on 62-88% of 16
        runs (docs/learner.md section 14).
    """

    dynamics_size: int = eqx.field(static=True, default=8)
    control_size: int = eqx.field(static=True, default=32)
    elite: int = eqx.field(static=True, default=3)
    crossover_rate: float = 0.67
    dynamics_mutation_scale: float = 1.0
    control_mutation_scale: float = 2.0
    dynamics_step_adaptation: float = 0.0
    control_step_adaptation: float = 0.0
    dynamics_horizon: int = eqx.field(static=True, default=1)
    control_horizon: int = eqx.field(static=True, default=5)
    fitness: str = eqx.field(static=True, default="window")
    window: int = eqx.field(static=True, default=4)
    inverse_window: int = eqx.field(static=True, default=20)
    inject_estimate: bool = eqx.field(static=True, default=True)
    generations_per_step: int = eqx.field(static=True, default=1)
    control_substeps: int = eqx.field(static=True, default=20)
    model_substeps: int = eqx.field(static=True, default=0)
    model_sweeps: int | str = eqx.field(static=True, default="auto")
    control_starts: int = eqx.field(static=True, default=1)
    state_weights: Float[Array, "6"] = eqx.field(
        default_factory=lambda: jnp.array([1e3, 1e3, 0.0, 0.0, 180.0 / math.pi, 0.0])
    )
    tracking_weights: Float[Array, "3"] = eqx.field(
        default_factory=lambda: jnp.array([1.0, 1.0, 0.01])
    )
    gain_weights: Float[Array, "6"] = eqx.field(
        default_factory=lambda: jnp.array([0.0, 1e-7, 0.0, 0.0, 0.0, 1e-7])
    )
    smoothing_time: float = 5.0
    switch_prediction_error: float = 2e-3
    switch_tracking_error: float = 0.05
    fallback_prediction_error: float = 1e-2
    fallback_distance: float = 0.15
    fallback_rule: str = eqx.field(static=True, default="compare")
    min_learning_time: float = 60.0
    stall_time: float = 0.0
    excitation: float = eqx.field(static=True, default=0.0)
    probe_after: float = eqx.field(static=True, default=0.0)
    probe_time: float = eqx.field(static=True, default=2.0)
    change_steps: int = eqx.field(static=True, default=5)
    stall_speed: float = 0.25
    identifiable_rel_width: float = 0.05
    interval_floor: float = 0.005
    evidence_forgetting: float = 0.995
    evidence_weight: float = 1.0
    evidence_unexcited_rate: float = 0.1
    score_correlation: float = 0.7
    conflict_ratio: float = 0.25
    challengers: int = eqx.field(static=True, default=16)
    line_challengers: int = eqx.field(static=True, default=15)
    line_ratio: float = 0.9
    neighbour_challengers: bool = eqx.field(static=True, default=True)
    range_test: bool = eqx.field(static=True, default=True)
    range_factor: float = 2.0
    range_margin: float = 1.0
    innovation_gate: float = 3.0
    innovation_move_bound: float = 3.0
    gain_smoothing_time: float = 0.0
    evidence_center: str = eqx.field(static=True, default="auto")

    def traced(self) -> LearnerConfig:
        """A copy with every float setting (thresholds, rates, times, weights' scales) as a
        float32 array. Under :func:`equinox.filter_jit` a Python float is a constant of the
        compiled loop, so a run with another value compiles it again; as arrays they are
        traced, and the runs share one program (a sweep over a setting is a ``vmap``). The
        static settings (sizes, horizons, modes) still shape the program."""
        floats = {
            field.name: jnp.float32(getattr(self, field.name))
            for field in dataclasses.fields(self)
            if not field.metadata.get("static") and isinstance(getattr(self, field.name), float)
        }
        return dataclasses.replace(self, **floats)

    @classmethod
    def paper(cls) -> LearnerConfig:
        """Table 2 as printed, with the paper's fitness (Eq. 4 from the estimate one step
        back, Eq. 7 from the current state only) and a single injected dynamics member."""
        return cls(
            control_size=8,
            # the earlier switch and plain forgetting: the gate and the 60 s were measured to
            # help the window mode with 32 candidates and to hurt this mode (docs/learner.md)
            min_learning_time=20.0,
            evidence_unexcited_rate=1.0,
            fitness="paper",
            dynamics_horizon=1,
            control_horizon=2,
            control_starts=1,
            inject_estimate=False,
            fallback_rule="threshold",
            # reports from every step, as before the range test (docs/learner.md section 4)
            range_test=False,
            # the wider control mutation was measured in the default mode only (section 7)
            control_mutation_scale=1.0,
        )


class Estimates(eqx.Module):
    """What the data so far say about each coefficient."""

    value: Float[Array, " D"]
    low: Float[Array, " D"]
    high: Float[Array, " D"]
    std: Float[Array, " D"]
    identifiable: Bool[Array, " D"]
    evidence: Float[Array, " D"]  # the accumulated-evidence (Gauss-Newton) estimate


class LearnerState(eqx.Module):
    key: Key
    dynamics: PopulationState
    control: PopulationState
    poses: Float[Array, "H 3"]  # estimated poses, oldest first
    velocities: Float[Array, "H 3"]  # model-based [vx, vy, omega]
    actions: Float[Array, "H 2"]  # applied actions (after actuator limits)
    periods: Float[Array, " H"]  # the duration [s] of the period that ended at each step
    features: Float[Array, "H F"]  # policy features at each step
    valid: Bool[Array, " H"]
    estimate_history: Float[Array, "H 6"]  # the estimator's full states
    information: Float[Array, "C D D"]  # per pose component: sum J^T J
    gradient: Float[Array, "C D"]  # per pose component: sum J^T (J theta0 - r0)
    residual_ss: Float[Array, " C"]
    residual_count: Float[Array, ""]
    residual_lag: Float[Array, " C"]  # sum of r_k r_{k-1} (lag-1 autocovariance)
    residual_prev: Float[Array, " C"]  # the last transition's residual (0 if none)
    score_products: Float[Array, "C D C D"]  # robust covariance's meat: sum of score products
    score_trail: Float[Array, "C D"]  # kernel-weighted sum of the past scores
    # the same four from the located information only (the range test): what is reported
    located_information: Float[Array, "C D D"]
    located_gradient: Float[Array, "C D"]
    located_products: Float[Array, "C D C D"]
    located_trail: Float[Array, "C D"]
    located_count: Float[Array, " D"]  # located steps per coefficient (forgotten likewise)
    # the same count under the robust covariance's kernel (effective degrees of freedom):
    # sum_{j,l} phi^|j-l| x_j x_l and its trail sum_j phi^(k-j) x_j, x_j = located at step j
    located_kernel: Float[Array, " D"]
    located_count_trail: Float[Array, " D"]
    prediction_error: Float[Array, ""]  # smoothed one-step position error [m]
    tracking_error: Float[Array, ""]  # smoothed predicted tracking error [m]
    learned_active: Bool[Array, ""]
    forward_speed: Float[Array, ""]  # smoothed V . b1 [m/s] (the stall fallback)
    stall_hold: Float[Array, ""]  # time left [s] for the baseline after a stall
    # probing (an option): driving time [s] since each coefficient was last located or
    # probed, and the time left [s] for the baseline's probe
    probe_clock: Float[Array, " D"]
    probe_hold: Float[Array, ""]
    gated_run: Float[Array, ""]  # consecutive located steps far outside the located estimate
    identified: Bool[Array, " D"]  # reported identifiable at some step of this drive
    first_switch_time: Float[Array, ""]
    switches: Int[Array, ""]
    steps: Int[Array, ""]
    evidence_resets: Int[Array, ""]  # prior-data conflicts so far (evidence discarded)
    chain_velocities: Float[Array, "K1 3"]  # self-carried velocities: challengers, GA best
    chain_error: Float[Array, " K1"]  # their smoothed whitened one-step pose errors
    chain_history: Float[Array, "K H 3"]  # the challengers' velocities at the last H steps
    acting_gains: Float[Array, " G"]  # the gains that act (smoothed GA best; NaN at start)
    # paper mode's pipelined probes: centre, step and first-leg predictions for the next step
    probe_center: Float[Array, " D"]
    probe_step: Float[Array, " D"]
    probe_first_leg: Float[Array, "R 6"]


#: what a learner carries from an earlier drive into a warm start (:meth:`Learner.warm_started`):
#: the dynamics population's best (among fresh uniform members), the control population (the
#: gains), the residual statistics (the sensor's noise) and the acting gains. Not the
#: histories and everything tied to the last steps of that drive (the window, the carried
#: velocities and the challengers' smoothed errors, the kernel trails of the last scores,
#: the smoothed errors and the switching state), nor the PRNG key: they start afresh.
KNOWLEDGE = (
    "dynamics",
    "control",
    "residual_ss",
    "residual_count",
    "residual_lag",
    "acting_gains",
)
#: the accumulated evidence, carried as well only with ``warm_started(..., evidence=True)``:
#: it makes the intervals narrow from the first period, and wrong where the ground is not
#: the same (``docs/learner.md`` section 15)
EVIDENCE = (
    "information",
    "gradient",
    "score_products",
    "located_information",
    "located_gradient",
    "located_products",
    "located_count",
    "located_kernel",
)


class LearnerInfo(eqx.Module):
    """Per-step output for the trace."""

    acted: Int[Array, ""]
    model_best: Float[Array, " D"]  # the GA's best dynamics member this step
    estimates: Estimates
    gains: Float[Array, " G"]  # the control population's best this step
    acting_gains: Float[Array, " G"]  # the gains the learned policy acts with
    prediction_error: Float[Array, ""]
    tracking_error: Float[Array, ""]
    # this step's model-predicted tracking errors [m] of the GA's best gains and of the
    # baseline (NaN unless fallback_rule is "compare"), which the compare rule weighs
    learned_tracking: Float[Array, ""]
    baseline_tracking: Float[Array, ""]
    dynamics_fitness: Float[Array, ""]
    control_fitness: Float[Array, ""]
    evidence_reset: Bool[Array, ""]  # this step's window contradicted the evidence
    velocity_reset: Bool[Array, ""]  # a challenger's own velocities replaced the stored ones
    located: Bool[Array, " D"]  # the range test: this step's information on each counted
    stalled: Bool[Array, ""]  # the stall fallback holds the baseline in control
    probing: Bool[Array, ""]  # a probe (an option) holds the baseline in control
    ground_changed: Bool[Array, ""]  # the located evidence started again (probing's test)


#: transitions in the residual statistics before a step's evidence is whitened and counted
MIN_WHITENING_RESIDUALS = 5.0


def _is_none(x) -> bool:
    return x is None


def _strong(leaf):
    return jax.lax.convert_element_type(leaf, leaf.dtype) if eqx.is_array(leaf) else leaf


def forgetting_gate(information, J, keep, unexcited_rate=0.1):
    """Per-component forgetting factor of the accumulated evidence, gated by excitation.

    ``information`` ``(C, D, D)`` is the accumulated ``sum J^T J``, ``J`` ``(C, D)`` this
    step's Jacobian. The old evidence fades only as fast as new information arrives: the
    factor is ``keep`` once this step's information reaches ``(1 - keep)`` of the
    accumulated (the steady state under persistent excitation, where plain exponential
    forgetting would give the same), and ``1 - unexcited_rate (1 - keep)`` when the step
    carries none (no slip: the data say nothing new about the friction, so what is known is
    kept, with a memory ``1 / unexcited_rate`` times longer, about 400 s by default, so that
    an estimate the drive no longer checks loosens slowly instead of never)."""
    D = J.shape[1]
    # written out over the D coefficients: no library reduction in the hot path
    new = sum(J[:, d] ** 2 for d in range(D))
    old = sum(information[:, d, d] for d in range(D))
    excitation = jnp.clip(new / jnp.maximum((1.0 - keep) * old, 1e-30), 0.0, 1.0)
    return 1.0 - (1.0 - keep) * jnp.maximum(excitation, unexcited_rate)


def correlation_inflation(lag, sum_of_squares):
    """Variance inflation ``(1 + rho) / (1 - rho)`` for residuals with lag-1
    autocorrelation ``rho = lag / sum_of_squares`` (clipped to ``[0, 0.95]``): the
    effective-sample-size correction of an AR(1) residual sequence. Successive one-step
    residuals are correlated by model error and the estimator's smoothing; ignoring it
    makes the intervals too narrow."""
    rho = jnp.clip(lag / jnp.maximum(sum_of_squares, 1e-30), 0.0, 0.95)
    return (1.0 + rho) / (1.0 - rho)


def accumulate_scores(products, trail, score, gate, correlation):
    """One step of the robust covariance's meat with forgetting and an exponential kernel.

    ``score`` ``(C, D)`` is this step's per-component score ``J_c e_c``; ``gate`` ``(C,)``
    the forgetting factors of the information. With the weight ``w_j`` that the forgetting
    leaves on step ``j``, the meat is ``sum_{j, l} phi^|j - l| w_j w_l s_j s_l^T`` (``phi`` =
    ``correlation``), kept as ``products`` ``(C, D, C, D)`` and ``trail`` ``(C, D)`` =
    ``sum_j phi^(k - j) w_j s_j``. The kernel ``phi^|h|`` is a valid autocorrelation, so the
    meat stays positive semi-definite; like Bartlett's kernel it down-weights the longer
    lags. Returns ``(products, trail)``."""
    past = correlation * gate[:, None] * trail
    gate2 = gate[:, None, None, None] * gate[None, None, :, None]
    products = (
        gate2 * products
        + score[:, :, None, None] * score[None, None, :, :]
        + score[:, :, None, None] * past[None, None, :, :]
        + past[:, :, None, None] * score[None, None, :, :]
    )
    return products, score + past


def robust_variance(cov, products):
    """Diagonal of the sandwich ``A^-1 M A^-1``: ``cov`` = ``A^-1`` ``(D, D)``, ``M`` =
    ``sum_{c, c'} products_{c c'}``, the products of the whitened scores (written out over
    the few components: no library reductions in the hot path)."""
    C, D = products.shape[0], products.shape[1]
    meat = sum(products[i, :, j, :] for i in range(C) for j in range(C))
    return jnp.stack(
        [
            sum(cov[d, i] * meat[i, j] * cov[j, d] for i in range(D) for j in range(D))
            for d in range(D)
        ]
    )


_T_TABLE = 64


def t_quantile(dof):
    """97.5% quantile of Student's t with ``dof`` degrees of freedom (rounded down; a table
    from SciPy up to 64, the normal's 1.96 beyond; ``inf`` below 1): the 95% interval of a
    coefficient estimated from few located steps, a slide of a few control periods, is
    far wider than the normal's."""
    from scipy.stats import t

    table = jnp.asarray(t.ppf(0.975, np.arange(1, _T_TABLE + 1)), jnp.float32)
    index = jnp.clip(jnp.floor(dof).astype(jnp.int32) - 1, 0, _T_TABLE - 1)
    return jnp.where(dof < 1.0, jnp.inf, jnp.where(dof >= _T_TABLE + 1, 1.96, table[index]))


def accumulate_count(count, kernel, trail, added, kept, correlation):
    """One step of the located count and of the same count under the kernel: ``count`` =
    ``sum_j w_j x_j``, ``kernel`` = ``sum_{j,l} phi^|j - l| w_j w_l x_j x_l`` and ``trail`` =
    ``sum_j phi^(k - j) w_j x_j``, with ``x_j`` this step's ``added`` (0 or 1 per
    coefficient), the old weights ``w_j`` multiplied by ``kept`` and ``phi`` =
    ``correlation``. Returns ``(count, kernel, trail)``."""
    count = kept * count + added
    kernel = kept**2 * kernel + added + 2.0 * correlation * kept * added * trail
    trail = added + correlation * kept * trail
    return count, kernel, trail


def effective_count(state) -> Float[Array, " D"]:
    """Located steps per coefficient, counted as independent ones under the robust
    covariance's kernel: ``n_eff = n^2 / sum_{j,l} phi^|j - l| x_j x_l`` (``x_j`` = 1 where
    step ``j`` located the coefficient, forgotten as the evidence is). The sandwich already
    treats the scores of successive steps as correlated by ``phi``; the interval's ``t``
    quantile does the same with its degrees of freedom. Steps far apart count one each; a
    burst of consecutive located steps (one slide) counts about ``(1 - phi) / (1 + phi)`` of
    a step each (docs/learner.md section 4)."""
    n = state.located_count
    return jnp.where(state.located_kernel > 0.0, n**2 / jnp.maximum(state.located_kernel, 1e-30), n)


def _probe_step(theta):
    """Central-difference step of the evidence probes around ``theta``."""
    return 1e-2 * jnp.maximum(jnp.abs(theta), 0.1)


def _shift(buffer, value):
    return jnp.concatenate([buffer[1:], value[None]], axis=0)


def _check_shape(name: str, value, shape: tuple, what: str) -> None:
    """``ValueError`` naming ``name`` where ``value`` is not of ``shape``."""
    if isinstance(value, (list, tuple)):  # numbers or tracers: a pytree under jit
        got = (len(value), *np.shape(value[0])) if len(value) else (0,)
    else:
        got = np.shape(value)
    if got != shape:
        raise ValueError(f"{name}: must be {what} of shape {shape}, got shape {got}")


def _seconds(name: str, value) -> np.float32:
    """A finite time [s] as float32; ``ValueError`` naming ``name`` otherwise."""
    try:
        seconds = np.float32(value)
    except (TypeError, ValueError):
        seconds = np.float32(np.nan)
    if seconds.shape != () or not np.isfinite(seconds):
        raise ValueError(f"{name}: must be a finite number of seconds, got {value!r}")
    return seconds


def _period_or(period, dt):
    """A told period's duration [s], or ``dt`` where it is not a positive finite number."""
    period = jnp.asarray(period, float)
    return jnp.where(jnp.isfinite(period) & (period > 0), period, dt)


#: the learner model's Gauss-Seidel sweeps under ``LearnerConfig.model_sweeps="auto"`` for a
#: model whose coefficients act on separate contacts
AUTO_MODEL_SWEEPS = 2


def _model_numerics(stepper: MoreauStepper, config: LearnerConfig, model) -> MoreauStepper:
    """``stepper`` with the config's ``model_substeps`` / ``model_sweeps`` where > 0, and
    ``"auto"`` sweeps resolved for ``model`` (``LearnerConfig``)."""
    sweeps = config.model_sweeps
    if sweeps == "auto":
        shared = bool(getattr(model, "contact_groups", ()))
        sweeps = 0 if shared else min(AUTO_MODEL_SWEEPS, stepper.sweeps)
    changes = {
        name: value
        for name, value in (("substeps", config.model_substeps), ("sweeps", sweeps))
        if value > 0
    }
    return dataclasses.replace(stepper, **changes) if changes else stepper


class Learner(eqx.Module):
    """The GA learner with the baseline as fallback, as a closed-loop controller.

    Build it with :meth:`Learner.for_scenario`. Controller protocol (the runner's):
    ``init(key, observation) -> state`` and
    ``step(state, observation, time) -> (state, action, info)``.
    """

    config: LearnerConfig
    model: eqx.Module  # a model structure (models.py): FrictionModel by default
    policy: GainPolicy
    context: ModelContext
    control_context: ModelContext
    baseline: BaselineParams
    track: Track
    desired_speed: Float[Array, ""] | float
    look_ahead: Float[Array, ""] | float
    dynamics_population: Population
    control_population: Population
    #: a state of an earlier drive whose KNOWLEDGE fields ``init`` starts from (warm start),
    #: and its EVIDENCE fields too where ``prior_evidence``; ``None``, ``False``: a cold start
    #: (no defaults, so that a subclass may add fields without them)
    prior: LearnerState | None
    prior_evidence: bool = eqx.field(static=True)
    #: ``step`` takes ``measured`` (the closed loop and :class:`OnlineLearner` pass it)
    takes_measured = True
    #: ``step`` takes ``period`` (the closed loop passes it where the periods vary)
    takes_period = True
    #: ``step`` takes ``applied`` (:class:`OnlineLearner` passes it where the rover tells it)
    takes_applied = True

    @classmethod
    def for_scenario(
        cls,
        scenario: Scenario,
        config: LearnerConfig | None = None,
        model=None,
        policy=None,
        baseline: BaselineParams | None = None,
        model_stepper: MoreauStepper | None = None,
    ) -> Learner:
        """A learner that knows what a rover's designer knows: its own geometry and mass,
        gravity, the slope (Eq. 16's ``delta``), the track and the desired speed, but not
        the friction coefficients. ``model_stepper`` defaults to the simulator's own;
        ``config.model_substeps`` and ``config.model_sweeps``, where > 0, replace its
        substeps and sweeps."""
        config = config or LearnerConfig()
        model = model or FrictionModel()
        policy = policy or GainPolicy()
        if config.control_horizon < 1:
            raise ValueError(f"control_horizon: {config.control_horizon}; must be at least 1")
        if not 0.0 <= float(config.stall_speed) < 1.0:
            raise ValueError(f"stall_speed: {config.stall_speed}; must be in [0, 1)")
        if not (math.isfinite(float(config.excitation)) and float(config.excitation) >= 0.0):
            raise ValueError(f"excitation: {config.excitation}; must be finite and >= 0 (0: off)")
        if not float(config.probe_after) >= 0.0:
            raise ValueError(f"probe_after: {config.probe_after}; must be >= 0 (0: off)")
        if not float(config.probe_time) > 0.0:
            raise ValueError(f"probe_time: {config.probe_time}; must be > 0")
        if config.model_sweeps != "auto" and not (
            type(config.model_sweeps) is int and config.model_sweeps >= 0
        ):
            raise ValueError(
                f"model_sweeps: {config.model_sweeps!r}; must be 'auto' or an integer >= 0"
                " (0: the truth's)"
            )
        if config.model_substeps < 0:
            raise ValueError(
                f"model_substeps: {config.model_substeps}; must be >= 0 (0: the truth's)"
            )
        if config.change_steps < 1:
            raise ValueError(f"change_steps: {config.change_steps}; must be at least 1")
        if not 0.0 <= float(config.interval_floor) < float(config.identifiable_rel_width):
            raise ValueError(
                f"interval_floor: {config.interval_floor}; must be in [0, identifiable_rel_width)"
            )
        if not float(config.innovation_move_bound) >= 0.0:
            raise ValueError(
                f"innovation_move_bound: {config.innovation_move_bound}; must be >= 0 (0: off)"
            )
        if not float(config.innovation_gate) > 0.0:
            raise ValueError(f"innovation_gate: {config.innovation_gate}; must be > 0 (inf: off)")
        if config.evidence_center not in ("auto", "best", "located"):
            raise ValueError(
                f"evidence_center: {config.evidence_center!r} is not 'auto', 'best' or 'located'"
            )
        if config.fallback_rule not in ("threshold", "compare"):
            raise ValueError(
                f"fallback_rule: {config.fallback_rule!r} is not 'threshold' or 'compare'"
            )
        gains = policy.lower.shape[0]
        if config.gain_weights.shape != (gains,):
            raise ValueError(
                f"gain_weights: {config.gain_weights.shape[0]} entries for a policy of {gains}"
                " gains (policies.gain_weights_for builds them)"
            )
        context = ModelContext(
            vehicle=scenario.vehicle,
            gravity=scenario.gravity,
            slope=scenario.terrain.slope,
            dt=scenario.dt,
            stepper=_model_numerics(model_stepper or scenario.stepper, config, model),
        )
        # the control rollouts: the model's numerics at fewer substeps
        control_stepper = dataclasses.replace(context.stepper, substeps=config.control_substeps)
        control_context = eqx.tree_at(lambda c: c.stepper, context, control_stepper)
        injected = 2 if config.inject_estimate else 1
        dyn = Population(
            lower=model.lower,
            upper=model.upper,
            size=config.dynamics_size,
            elite=config.elite,
            injected=injected,
            crossover_rate=config.crossover_rate,
            mutation_scale=config.dynamics_mutation_scale,
            step_adaptation=config.dynamics_step_adaptation,
        )
        ctrl = Population(
            lower=policy.lower,
            upper=policy.upper,
            size=config.control_size,
            elite=config.elite,
            injected=1,
            crossover_rate=config.crossover_rate,
            mutation_scale=config.control_mutation_scale,
            step_adaptation=config.control_step_adaptation,
        )
        return cls(
            config=config,
            model=model,
            policy=policy,
            context=context,
            control_context=control_context,
            baseline=baseline or BaselineParams(wheelbase=scenario.vehicle.wheelbase),
            track=scenario.track,
            desired_speed=scenario.desired_speed,
            look_ahead=scenario.look_ahead,
            dynamics_population=dyn,
            control_population=ctrl,
            prior=None,
            prior_evidence=False,
        )

    def warm_started(self, knowledge: LearnerState, evidence: bool = False) -> Learner:
        """This learner, starting each run from what ``knowledge`` had learned: a state of
        a learner of the same layout (the end of an earlier drive: a batch run's
        ``controller_state``, or :meth:`OnlineLearner.restore`'s). ``init`` then carries
        over its :data:`KNOWLEDGE` (the dynamics population's best among fresh uniform
        members, the control population, the residual statistics, the acting gains) and
        starts the rest afresh: a rover on known ground the next day, wherever it stands.
        Every interval rests on this drive's data only, so knowledge from other ground
        does not make them lie.

        ``evidence``: carry the accumulated evidence (:data:`EVIDENCE`) as well, for ground
        known to be the same: the intervals are then narrow from the first period, and
        wrong, reported identifiable, where the ground differs (measured in
        ``docs/learner.md`` section 15). The settings are this learner's
        (``min_learning_time`` still holds the baseline in control for that long; set it
        lower to let the carried gains act sooner)."""
        learner = eqx.tree_at(lambda le: le.prior, self, knowledge, is_leaf=_is_none)
        return dataclasses.replace(learner, prior_evidence=bool(evidence))

    @property
    def located_center(self) -> bool:
        """Whether the evidence is linearised at the located estimate
        (``LearnerConfig.evidence_center``)."""
        center = self.config.evidence_center
        return center == "located" or (
            center == "auto" and bool(getattr(self.model, "contact_groups", ()))
        )

    @property
    def challenger_set(self):
        """``(K, D)`` fixed challengers: a Halton set ``u`` in ``[0, 1]^D`` mapped to
        ``lower + (upper - lower) u^2`` (denser near the lower bounds, where friction
        coefficients usually lie)."""
        from scipy.stats import qmc

        K, D = self.config.challengers, self.model.lower.shape[0]
        # the unscrambled sequence starts at the origin: skip it
        u = qmc.Halton(d=D, scramble=False).random(K + 1)[1:]
        return self.model.lower + (self.model.upper - self.model.lower) * jnp.asarray(u**2)

    @property
    def chain_count(self) -> int:
        """Challengers in all: the fixed set and the lines through the GA's best."""
        c = self.config
        D = self.model.lower.shape[0]
        neighbours = 2 * (3**D - 1) if c.neighbour_challengers else 0
        return c.challengers + D * c.line_challengers + neighbours

    def challengers_around(self, best):
        """``(chain_count, D)`` challengers of a step whose GA best is ``best``: the fixed
        set, then per coefficient the line through ``best`` (see ``line_challengers``)."""
        L, D = self.config.line_challengers, best.shape[0]
        parts = [self.challenger_set] if self.config.challengers else []
        if L:
            lower, upper = self.model.lower, self.model.upper
            # L levels, geometric over a factor 2^7 towards the lower bound
            ratio = 2.0 ** (-7.0 / max(L - 1, 1))
            levels = lower + (upper - lower) * ratio ** jnp.arange(L, dtype=best.dtype)[:, None]
            for d in range(D):
                parts.append(jnp.tile(best, (L, 1)).at[:, d].set(levels[:, d]))
        if self.config.neighbour_challengers:
            # the 3^D - 1 joint neighbours of best, every coefficient scaled from its lower
            # bound by 2^-s, 1 or 2^s, at a coarse (s = 1/2) and a fine (s = 1/8) scale: a
            # pattern search across coupled valleys (3^D grows fast: meant for few coefficients)
            lower, upper = self.model.lower, self.model.upper
            grid = np.stack(np.meshgrid(*[np.array([-1.0, 0.0, 1.0])] * D, indexing="ij"))
            steps = grid.reshape(D, -1).T
            steps = steps[np.any(steps != 0, axis=1)]
            for scale in (0.5, 0.125):
                factor = jnp.asarray(2.0 ** (scale * steps), best.dtype)
                parts.append(jnp.clip(lower + (best - lower) * factor, lower, upper))
        return jnp.concatenate(parts).astype(best.dtype)

    @property
    def history(self) -> int:
        c = self.config
        return max(c.window, c.inverse_window, c.dynamics_horizon) + 1

    @property
    def probe_count(self) -> int:
        """Rows of the evidence probes: the centre, +-step per coefficient (central
        differences) and, with the range test, up and down by ``range_factor``."""
        D = self.model.lower.shape[0]
        return (4 if self.config.range_test else 2) * D + 1

    # ------------------------------------------------------------------ init
    def init(self, key: Key, observation: Observation) -> LearnerState:
        key, key_d, key_c = jax.random.split(key, 3)
        H = self.history
        D = self.model.lower.shape[0]
        features = self.policy.features(observation)
        zero = jnp.zeros((), float)
        centre = 0.5 * (self.model.lower + self.model.upper)
        fresh = LearnerState(
            key=key,
            dynamics=self.dynamics_population.init(key_d),
            control=self.control_population.init(key_c),
            poses=jnp.zeros((H, 3)),
            velocities=jnp.zeros((H, 3)),
            actions=jnp.zeros((H, 2)),
            periods=jnp.full((H,), self.context.dt, float),
            features=jnp.zeros((H, features.shape[0])),
            valid=jnp.zeros((H,), bool),
            estimate_history=jnp.zeros((H, 6)),
            information=jnp.zeros((3, D, D)),
            gradient=jnp.zeros((3, D)),
            residual_ss=jnp.zeros((3,)),
            residual_count=zero,
            residual_lag=jnp.zeros((3,)),
            residual_prev=jnp.zeros((3,)),
            score_products=jnp.zeros((3, D, 3, D)),
            score_trail=jnp.zeros((3, D)),
            located_information=jnp.zeros((3, D, D)),
            located_gradient=jnp.zeros((3, D)),
            located_products=jnp.zeros((3, D, 3, D)),
            located_trail=jnp.zeros((3, D)),
            located_count=jnp.zeros((D,)),
            located_kernel=jnp.zeros((D,)),
            located_count_trail=jnp.zeros((D,)),
            prediction_error=jnp.asarray(jnp.inf),
            tracking_error=jnp.asarray(jnp.inf),
            learned_active=jnp.zeros((), bool),
            forward_speed=jnp.zeros(()),
            stall_hold=jnp.zeros(()),
            probe_clock=jnp.zeros((D,)),
            probe_hold=jnp.zeros(()),
            gated_run=jnp.zeros(()),
            identified=jnp.zeros((D,), bool),
            first_switch_time=jnp.asarray(jnp.nan),
            switches=jnp.zeros((), jnp.int32),
            steps=jnp.zeros((), jnp.int32),
            evidence_resets=jnp.zeros((), jnp.int32),
            chain_velocities=jnp.zeros((self.chain_count + 1, 3)),
            chain_error=jnp.full((self.chain_count + 1,), jnp.inf),
            chain_history=jnp.zeros((self.chain_count, H, 3)),
            acting_gains=jnp.full(self.policy.lower.shape, jnp.nan),
            # inside the bounds (no transition is scored at the first step anyway)
            probe_center=centre,
            probe_step=_probe_step(centre),
            probe_first_leg=jnp.zeros((self.probe_count, 6)),
        )
        return fresh if self.prior is None else self._carry_over(fresh)

    def _carry_over(self, fresh: LearnerState) -> LearnerState:
        """``fresh`` with the prior's :data:`KNOWLEDGE` (and :data:`EVIDENCE` where
        ``prior_evidence``); a prior of another layout (the checkpoint's
        :func:`~terralearn.learn.checkpoint.layout`) is a ``ValueError`` naming the field."""
        carried = []
        names = KNOWLEDGE + (EVIDENCE if self.prior_evidence else ())
        for name in names:
            old, new = getattr(self.prior, name), getattr(fresh, name)
            if checkpoint.layout(old) != checkpoint.layout(new):
                raise ValueError(
                    f"knowledge: its {name} has another layout than this learner's (another"
                    " model structure, population size or policy form)"
                )
            if name == "dynamics":
                # the earlier drive's best among fresh uniform members: on the same ground it
                # wins at once; on other ground the others search as in a cold start (the
                # carried population had contracted around the old coefficients); held to
                # this model's bounds, which may differ from the earlier learner's (a
                # pinned model of known friction, narrower bounds for a vehicle)
                best = jnp.clip(old.best, self.model.lower, self.model.upper)
                old = eqx.tree_at(
                    lambda p: (p.members, p.best), new, (new.members.at[0].set(best), best)
                )
            carried.append(old)
        return eqx.tree_at(lambda s: [getattr(s, n) for n in names], fresh, carried)

    # ------------------------------------------------------------ estimates
    def _residual_variance(self, state: LearnerState, inflated=True):
        """Per-component residual variance; ``inflated``: times the AR(1) correction of the
        effective sample size (for the information), else one step's (for the range test)."""
        D = self.model.lower.shape[0]
        n = jnp.maximum(state.residual_count, 1.0)
        floor = jnp.array([1e-10, 1e-10, 1e-11])  # below any sensor's noise [m^2, m^2, rad^2]
        variance = jnp.maximum(state.residual_ss / jnp.maximum(n - D, 1.0), floor)
        if not inflated:
            return variance
        return variance * correlation_inflation(state.residual_lag, state.residual_ss)

    def _system(self, information, gradient):
        """Normal equations of the accumulated evidence (whitened per component when each
        step was added) with the weak prior: ``(A, b)``."""
        span = self.model.upper - self.model.lower
        prior_precision = 1.0 / span**2
        prior_mean = 0.5 * (self.model.upper + self.model.lower)
        A = jnp.sum(information, axis=0) + jnp.diag(prior_precision)
        b = jnp.sum(gradient, axis=0) + prior_precision * prior_mean
        return A, b

    def _innovation_weight(self, state: LearnerState, J, r, center, with_far=False):
        """Square root of the innovation gate's weight on each residual component of this
        step's located evidence (whitened ``J`` (C, D), masked to the located coefficients,
        and residual ``r`` (C,), linearised at ``center``): Huber's weight
        ``min(1, k / |z_c|)`` on the normalised innovation ``z_c = e_c / sqrt(S_c)``, with
        ``e_c = r_c + J_c (theta - center)`` the step's residual predicted at the located
        estimate ``theta`` so far and ``S_c = 1 + J_c P J_c^T`` its predicted variance
        (``P`` the located covariance). A step the located estimate predicts within ``k``
        standard deviations counts in full; one far outside (a linearisation far from the
        estimate across a stick/slip hinge, a bad start state) is down-weighted, so that
        one step cannot overturn the evidence of many (``docs/learner.md`` section 4).
        Early, ``P`` is wide and ``S`` large: nothing is gated."""
        k = self.config.innovation_gate
        A, b = self._system(state.located_information, state.located_gradient)
        P = fit.spd_inverse(A)
        theta = P @ b
        D = J.shape[1]
        e = r + sum(J[:, d] * (theta[d] - center[d]) for d in range(D))
        S = 1.0 + sum(J[:, d] * P[d, f] * J[:, f] for d in range(D) for f in range(D))
        z = jnp.abs(e) / jnp.sqrt(S)
        weight = jnp.where(z > k, k / jnp.maximum(z, 1e-30), 1.0)
        # the move bound: the step's weights scaled by lambda = min(1, b / m0),
        # m0 = sqrt(g^T P g) with g = sum_c w_c J_c e_c, the move the weighted step would
        # make against the old evidence alone, in the located estimate's standard deviations;
        # the move with the step's own information added is at most lambda m0 <= b
        bound = self.config.innovation_move_bound
        g = [sum(weight[c] * J[c, d] * e[c] for c in range(J.shape[0])) for d in range(D)]
        m0 = jnp.sqrt(
            jnp.maximum(sum(g[d] * P[d, f] * g[f] for d in range(D) for f in range(D)), 0.0)
        )
        scale = jnp.where((bound > 0) & (m0 > bound), bound / jnp.maximum(m0, 1e-30), 1.0)
        if with_far:
            return jnp.sqrt(weight * scale), jnp.any(z > k)
        return jnp.sqrt(weight * scale)

    def estimates(self, state: LearnerState) -> Estimates:
        """Coefficient estimates from the accumulated one-step prediction errors
        (Gauss-Newton information, each step whitened with the per-component residual
        variances of its own time, and a weak prior of one bound range) and the GA's best
        member where the data do not identify them.

        What is reported (value, interval, identifiability) comes from the located
        information, the steps that passed the range test; ``evidence`` is the solution
        from all the information, which the window fitness uses to guide the search.

        The standard error is the larger of the model-based one and the robust (sandwich)
        one, ``A^-1 M A^-1`` with ``M`` the kernel-weighted products of the per-step scores:
        the robust one holds when the residuals are larger on the steps that carry the
        information (slip) or correlated in time (``docs/learner.md`` section 4). Where the
        Gauss-Newton solution lies outside the bounds its curvature means nothing, and the
        interval is the whole bound range."""
        D = self.model.lower.shape[0]
        A, b = self._system(state.information, state.gradient)
        evidence = jnp.clip(fit.spd_inverse(A) @ b, self.model.lower, self.model.upper)
        A, b = self._system(state.located_information, state.located_gradient)
        cov = fit.spd_inverse(A)
        theta = cov @ b
        robust_var = robust_variance(cov, state.located_products)
        std = jnp.sqrt(jnp.maximum(jnp.maximum(jnp.diagonal(cov), robust_var), 0.0))
        half = t_quantile(effective_count(state) - 1.0) * std
        scale = jnp.maximum(jnp.abs(theta), 1e-3)
        inside = (theta >= self.model.lower) & (theta <= self.model.upper)
        identifiable = (half <= self.config.identifiable_rel_width * scale) & (
            state.residual_count > D
        )
        identifiable &= inside
        ga = state.dynamics.best
        # the reported interval is never narrower than the floor (the start states' errors,
        # which the residual statistics miss); the value and the identifiability test use the
        # statistics' own width, so that nothing the learner does depends on the floor (below
        # identifiable_rel_width, the floor cannot change the test anyway)
        shown = jnp.maximum(half, self.config.interval_floor * scale)
        if self.config.range_test:
            # not identifiable: the GA's best, held to the located interval (the located
            # steps each bracket the coefficient, so a best outside is contradicted there)
            value = jnp.where(identifiable, theta, jnp.clip(ga, theta - half, theta + half))
            low, high = theta - shown, theta + shown
        else:
            # not identifiable: the curvature interval (from every step, one-sided ones
            # too) widened to hold the GA's best
            value = jnp.where(identifiable, theta, ga)
            low = jnp.where(identifiable, theta - shown, jnp.minimum(theta - shown, ga))
            high = jnp.where(identifiable, theta + shown, jnp.maximum(theta + shown, ga))
        # the whole range where the solution left the bounds
        low = jnp.clip(jnp.where(inside, low, self.model.lower), self.model.lower, self.model.upper)
        high = jnp.clip(
            jnp.where(inside, high, self.model.upper), self.model.lower, self.model.upper
        )
        return Estimates(
            value=value, low=low, high=high, std=std, identifiable=identifiable, evidence=evidence
        )

    # ------------------------------------------------------------------ step
    def step(
        self,
        state: LearnerState,
        observation: Observation,
        time,
        applied=None,
        measured=None,
        period=None,
    ):
        """One control period; returns ``(state, action, info)``.

        ``applied``: the action ``[phi, omega_w]`` the rover actually held over the period
        that ends with this observation, where it may differ from the one this learner
        returned at the previous step (a safety layer's override, a teleoperated stretch,
        actuators of their own; within the vehicle's limits, to which it is clipped).
        Both fitness functions propagate with the actions actually applied (Eqs. 3-4), so
        the learner learns from what the rover did. ``None`` (the closed loop's): the
        returned action, clipped to the limits; a non-finite entry keeps that one too.

        ``measured``: whether this period's estimate rests on a measurement (``False``
        where the pose reading was missing and the estimator only predicted through it).
        An unmeasured period is no evidence: no transition into or out of it enters
        either fitness, the evidence, the chains or the inverse model (the estimator's
        extrapolation is not the rover's motion). ``None``: measured.

        ``period``: the duration [s] of the period that ends with this observation, where
        the rover's control loop does not keep the nominal period ``dt`` exactly (its
        clock's time between the two measurements). Every prediction of a transition of
        the fitness functions, the evidence and the chains then integrates the model over
        that transition's own period (``docs/learner.md`` section 10); the control
        rollouts, which look ahead, use ``dt``. A non-finite or non-positive period counts
        as ``dt``. ``None`` (the default; the closed loop's unless its periods vary): every
        period is ``dt``, and the model's calls are those of a learner that knows no other.
        """
        c = self.config
        ctx = self.context
        timed = period is not None  # static: the model calls take a period per row
        estimate = observation.state
        pose = estimate[jnp.array([0, 1, 4])]

        # 1. model-based velocity for the previous step is already stored; push this step
        #    with the estimator's velocities for now (replaced below by the model's).
        poses = _shift(state.poses, pose)
        velocities = _shift(state.velocities, estimate[jnp.array([2, 3, 5])])
        measured = jnp.ones((), bool) if measured is None else jnp.asarray(measured, bool)
        valid = _shift(state.valid, measured)
        history = _shift(state.estimate_history, estimate)
        if timed:
            period = _period_or(period, ctx.dt)
        periods = _shift(state.periods, period if timed else jnp.asarray(ctx.dt, float))
        # transitions j-1 -> j exist where both ends are valid
        starts = jnp.concatenate(
            [poses[:-1, :2], velocities[:-1, :2], poses[:-1, 2:], velocities[:-1, 2:]], axis=1
        )
        targets = jnp.concatenate(
            [
                poses[1:, :2],
                jnp.zeros_like(poses[1:, :2]),
                poses[1:, 2:],
                jnp.zeros_like(poses[1:, 2:]),
            ],
            axis=1,
        )
        transition_valid = valid[:-1] & valid[1:]
        # evidence only from transitions whose chain starts from a model-based velocity:
        # one whose chain start (the period before its start) was lost starts its second
        # leg from the estimator's velocities, poor after a dropout (docs/learner.md
        # section 10). Without lost readings this is transition_valid.
        ages = jnp.arange(valid.shape[0] - 1, -1, -1)  # periods before this one
        lost = (ages <= state.steps) & ~valid  # a period of this drive without a reading
        anchored = transition_valid & jnp.concatenate([jnp.ones((1,), bool), ~lost[:-2]])
        actions = state.actions  # actions[j] was applied after pose j (j < H - 1 matter)
        if applied is not None:  # what the rover held since the previous step
            held = jnp.asarray(applied, actions.dtype)
            held = ctx.vehicle.clip_action(jnp.where(jnp.isfinite(held), held, actions[-1]))
            actions = actions.at[-1].set(held)
        applied_to = actions[1:]  # action applied at step j-1, aligned with transitions
        periods_to = periods[1:]  # and the period it was held for

        W = c.window
        key, key_d, key_c, key_r = jax.random.split(state.key, 4)

        # Every one-step prediction of this step in two batched model calls: each member on
        # the last W transitions, and the linearisation point with central differences
        # on the newest one (the residual's Jacobian for the evidence). Each prediction
        # is a two-step chain with pose resets: from the estimated pose two steps back
        # with the learner's model-based velocities to get the velocities one step back,
        # then from the estimated pose one step back with those velocities to the current
        # pose, which is compared. The estimator's velocities are not used: they are poor
        # (docs/model.md section 7).
        P = self.dynamics_population.size
        dyn_state = state.dynamics
        members = dyn_state.members
        D = members.shape[1]
        # linearisation point of the accumulated evidence: the GA's best member, which
        # the evidence prior in the window fitness keeps from drifting where the recent
        # window is silent
        theta_prev = state.dynamics.best
        center = theta_prev
        if self.located_center:
            # the located estimate where it exists inside the bounds (recursive Gauss-Newton
            # linearises at its own estimate), else the GA's best
            A_loc, b_loc = self._system(state.located_information, state.located_gradient)
            theta_loc = fit.spd_inverse(A_loc) @ b_loc
            usable = (
                jnp.isfinite(theta_loc)
                & (theta_loc >= self.model.lower)
                & (theta_loc <= self.model.upper)
                & (state.located_count > D)
            )
            center = jnp.where(usable, theta_loc, theta_prev)
        step_size = _probe_step(center)

        def probes_around(center, step):
            offsets = [jnp.zeros((1, D)), jnp.diag(step), -jnp.diag(step)]
            if c.range_test:  # up and down by range_factor (from 0.1 at least)
                scale = jnp.maximum(jnp.abs(center), 0.1)
                offsets += [
                    jnp.diag((c.range_factor - 1.0) * scale),
                    -jnp.diag((1.0 - 1.0 / c.range_factor) * scale),
                ]
            return center + jnp.concatenate(offsets, axis=0)

        probes = probes_around(center, step_size)
        n_probe = self.probe_count
        use_chains = c.fitness != "paper" and self.chain_count > 0
        K1 = self.chain_count + 1
        # rows of every enclosing vmap (a batch of rovers) merge into the model call's row
        # axis: one flat axis vectorises on the CPU where (rovers, rows) does not
        plain_predict = row_vmap(self.model.predict, (0, 0, 0, None))

        def timed_row(theta, start, action, duration):
            return self.model.predict(
                theta, start, action, eqx.tree_at(lambda cx: cx.dt, ctx, duration)
            )

        timed_predict = row_vmap(timed_row, (0, 0, 0, 0))

        def predict(thetas, starts, acts, durations):
            """The model over rows, each over its own period where ``timed``."""
            if timed:
                return timed_predict(thetas, starts, acts, durations)
            return plain_predict(thetas, starts, acts, ctx)

        chain_valid = valid[-W - 2 : -2]
        # the chain starts from the estimated poses with the learner's model-based
        # velocities (each the best model's prediction at its step)
        chain_starts = history.at[:, jnp.array([2, 3, 5])].set(velocities)
        variance = self._residual_variance(state)
        prior_center = self.estimates(state).evidence
        information_prior = jnp.sum(state.information, axis=0)

        def two_leg(thetas, n_members, extra, single=None):
            """Chained predictions for ``n_members`` members on the window and ``extra``
            rows on the newest transition (``thetas`` holds both, members first); the
            ``single`` ``(thetas, starts)`` rows join the second leg's call only (one step
            on the newest transition from their own starts)."""

            def tile(window, last):
                return jnp.concatenate(
                    [
                        jnp.tile(window, (n_members,) + (1,) * (window.ndim - 1)),
                        jnp.repeat(last[None], extra, 0),
                    ]
                )

            first_leg = predict(
                thetas,
                tile(chain_starts[-W - 2 : -2], chain_starts[-3]),
                tile(applied_to[-W - 1 : -1], applied_to[-2]),
                tile(periods_to[-W - 1 : -1], periods_to[-2]),
            )
            second_start = tile(starts[-W:], starts[-1])
            chain_ok = tile(chain_valid, chain_valid[-1])
            second_start = jnp.where(
                chain_ok[:, None] & jnp.all(jnp.isfinite(first_leg), axis=1, keepdims=True),
                second_start.at[:, jnp.array([2, 3, 5])].set(first_leg[:, jnp.array([2, 3, 5])]),
                second_start,
            )
            second_acts = tile(applied_to[-W:], applied_to[-1])
            second_periods = tile(periods_to[-W:], periods_to[-1])
            if single is None:
                return predict(thetas, second_start, second_acts, second_periods)
            single_thetas, single_starts = single
            n_single = single_thetas.shape[0]
            out = predict(
                jnp.concatenate([thetas, single_thetas]),
                jnp.concatenate([second_start, single_starts]),
                jnp.concatenate([second_acts, jnp.repeat(applied_to[-1][None], n_single, 0)]),
                jnp.concatenate([second_periods, jnp.repeat(periods_to[-1], n_single)]),
            )
            return out[: thetas.shape[0]], out[thetas.shape[0] :]

        def dynamics_fitness(members, window_predictions):
            if c.fitness == "paper":
                m = c.dynamics_horizon

                def paper_fitness(theta):
                    q = fit.paper_dynamics_fitness(
                        self.model,
                        ctx,
                        theta,
                        history[-1 - m],
                        applied_to[-m:],
                        estimate,
                        c.state_weights,
                        periods_to[-m:] if timed else None,
                    )
                    return jnp.where(jnp.all(valid[-1 - m :]), q, 0.0)

                q = jax.vmap(paper_fitness)(members)
                return q, q
            # whitened window errors plus the older evidence as a Gauss-Newton quadratic
            # (the marginalisation of a sliding-window estimator; docs/learner.md)
            window = jax.vmap(fit.window_dynamics_fitness, (0, None, None, None))(
                window_predictions, targets[-W:], anchored[-W:], 1.0 / variance
            ) * jnp.maximum(jnp.sum(anchored[-W:]), 1)
            delta = members - prior_center
            # delta_p^T I delta_p as a sum of D^2 products (a dot here becomes a library
            # call on the CPU, slower than the fused loop at this size)
            quadratic = sum(
                delta[:, i] * information_prior[i, j] * delta[:, j]
                for i in range(D)
                for j in range(D)
            )
            return window + c.evidence_weight * quadratic, window

        def evaluate_members(members):
            if c.fitness == "paper":
                return dynamics_fitness(members, None)[0]
            preds = two_leg(jnp.repeat(members, W, axis=0), members.shape[0], 0)
            return dynamics_fitness(members, preds.reshape(members.shape[0], W, -1))[0]

        def paper_and_probes():
            """Eq. 4 for every member (``m`` steps from the estimate ``m`` steps back) and
            the probes, in one batched model call (``m = 1``). The probes' two-leg chain
            is pipelined: their second leg runs now from the first leg computed at the
            previous step (with that step's probes), and the first leg of the next step's
            probes runs beside it. The linearisation point therefore lags one generation
            (docs/learner.md section 12)."""
            m = c.dynamics_horizon
            probes_now = probes_around(state.probe_center, state.probe_step)
            first_leg = state.probe_first_leg
            ok = chain_valid[-1] & jnp.all(jnp.isfinite(first_leg), axis=1, keepdims=True)
            last = jnp.repeat(starts[-1][None], n_probe, 0)
            probe_start = jnp.where(
                ok, last.at[:, jnp.array([2, 3, 5])].set(first_leg[:, jnp.array([2, 3, 5])]), last
            )
            thetas = jnp.concatenate([members, probes_now, probes])
            rows = jnp.concatenate(
                [
                    jnp.tile(history[-1 - m], (P, 1)),
                    probe_start,
                    jnp.repeat(chain_starts[-2][None], n_probe, 0),
                ]
            )
            acts = jnp.concatenate(
                [
                    jnp.repeat(applied_to[-m][None], P, 0),
                    jnp.repeat(applied_to[-1][None], 2 * n_probe, 0),
                ]
            )
            durations = jnp.concatenate(
                [jnp.repeat(periods_to[-m], P), jnp.repeat(periods_to[-1], 2 * n_probe)]
            )
            out = predict(thetas, rows, acts, durations)
            member_state = out[:P]
            for i in range(1, m):
                member_state = predict(
                    members,
                    member_state,
                    jnp.repeat(applied_to[i - m][None], P, 0),
                    jnp.repeat(periods_to[i - m], P),
                )
            q = jax.vmap(fit.state_fitness, (0, None, None))(
                member_state, estimate, c.state_weights
            )
            q = jnp.where(jnp.all(valid[-1 - m :]), q, 0.0)
            return q, out[P : P + n_probe], out[P + n_probe :]

        if c.fitness == "paper":  # Eq. 4 needs no window predictions: only the probes
            q, probe_predictions, probe_first_leg = paper_and_probes()
            lin_center, lin_step = state.probe_center, state.probe_step
        else:
            rows = jnp.concatenate([jnp.repeat(members, W, axis=0), probes], axis=0)
            if use_chains:
                # the challengers and the GA's best, each one step from the estimated pose
                # with its own carried velocities (docs/learner.md section 4)
                challengers = self.challengers_around(theta_prev)
                chain_thetas = jnp.concatenate([challengers, theta_prev[None]])
                chain_starts_now = (
                    jnp.repeat(starts[-1][None], K1, 0)
                    .at[:, jnp.array([2, 3, 5])]
                    .set(state.chain_velocities)
                )
                predictions, chain_out = two_leg(rows, P, n_probe, (chain_thetas, chain_starts_now))
            else:
                predictions, chain_out = two_leg(rows, P, n_probe), None
            probe_predictions = predictions[P * W :]
            probe_first_leg = state.probe_first_leg  # unused: the chain runs within the step
            lin_center, lin_step = center, step_size
            q, window_error = dynamics_fitness(members, predictions[: P * W].reshape(P, W, -1))
        # prior-data conflict: the recent window alone prefers another member by far (its
        # whitened error under conflict_ratio times the fittest member's), so the accumulated
        # evidence, a quadratic from linearisations that may have been made far from the
        # truth, contradicts the data and pins the population: discard it and rebuild
        if c.fitness == "paper":
            conflict = jnp.zeros((), bool)
        else:
            fittest_window = window_error[jnp.argmin(q)]
            conflict = jnp.isfinite(fittest_window) & (
                jnp.min(window_error) < c.conflict_ratio * fittest_window
            )
        # velocity trap: the stored velocities are the GA's best's own predictions, so a
        # wrong best can look right on the window. Chains that carry their own velocities
        # cannot hide it: when a challenger's smoothed error is far below the best's, the
        # velocities, the population and the evidence start again from the challenger.
        if use_chains:
            chain_ok = transition_valid[-1] & jnp.all(jnp.isfinite(chain_out), axis=1)
            chain_residual = jax.vmap(fit.pose_error, (0, None))(chain_out, targets[-1])
            chain_now = sum(chain_residual[:, i] ** 2 / variance[i] for i in range(3))
            beta_chain = jnp.clip(ctx.dt / c.smoothing_time, 0.0, 1.0)
            # the smoothing starts afresh after one smoothing time (the GA's best jumps
            # about at first, and its chain with it) and the test runs after two
            warmup = jnp.round(c.smoothing_time / ctx.dt).astype(jnp.int32)  # traced or not
            old_error = jnp.where(state.steps == warmup, jnp.inf, state.chain_error)
            # a step scores the chains only once the whitening variance rests on a few
            # residuals: just after an evidence reset it rests on one or two, and one
            # step's error whitened by it (10^4-10^5 times the usual) would swamp the
            # smoothed errors of every chain alike for half a minute
            # (docs/learner.md section 4)
            scored = chain_ok & anchored[-1] & (state.residual_count >= MIN_WHITENING_RESIDUALS)
            chain_error = jnp.where(
                scored,
                jnp.where(
                    jnp.isfinite(old_error),
                    old_error + beta_chain * (chain_now - old_error),
                    chain_now,
                ),
                old_error,
            )
            chain_velocities = jnp.where(
                chain_ok[:, None],
                chain_out[:, jnp.array([2, 3, 5])],
                estimate[jnp.array([2, 3, 5])][None],
            )
            chain_history = jnp.concatenate(
                [state.chain_history[:, 1:], chain_velocities[:-1, None]], axis=1
            )
            challenger = jnp.argmin(chain_error[:-1])
            armed = (state.steps >= 2 * warmup) & jnp.isfinite(chain_error[-1])
            trapped = armed & (chain_error[challenger] < c.conflict_ratio * chain_error[-1])
            conflict = conflict | trapped
            if c.line_challengers:  # the best line challenger, while it beats the GA's best
                liner = c.challengers + jnp.argmin(chain_error[c.challengers : -1])
                nudged = armed & (chain_error[liner] < c.line_ratio * chain_error[-1])
            chain_velocities = chain_velocities.at[-1].set(
                jnp.where(trapped, chain_velocities[challenger], chain_velocities[-1])
            )
            chain_error = chain_error.at[-1].set(
                jnp.where(trapped, chain_error[challenger], chain_error[-1])
            )
        else:
            chain_velocities, chain_error, chain_history = (
                state.chain_velocities,
                state.chain_error,
                state.chain_history,
            )
            trapped = jnp.zeros((), bool)
        dyn_state = self.dynamics_population.tell(dyn_state, q)
        theta_best = dyn_state.best

        # 2. accumulate evidence on the newest transition, linearised at the previous best
        predicted_now = probe_predictions[0]
        r0 = fit.pose_error(predicted_now, targets[-1])
        plus = jax.vmap(fit.pose_error, (0, None))(probe_predictions[1 : D + 1], targets[-1])
        minus = jax.vmap(fit.pose_error, (0, None))(
            probe_predictions[D + 1 : 2 * D + 1], targets[-1]
        )
        J = ((plus - minus) / (2.0 * lin_step[:, None])).T  # (3, D)
        predicted = transition_valid[-1] & jnp.all(jnp.isfinite(r0)) & jnp.all(jnp.isfinite(J))
        finite = predicted & anchored[-1]  # this step's evidence
        J = jnp.where(finite, J, 0.0)
        if c.range_test:
            # the step locates coefficient d from both sides only if moving it by the
            # factor either way worsens the prediction by the margin (a hinge does not)
            one_step = self._residual_variance(state, inflated=False)

            def whitened(r):
                return sum(r[..., i] ** 2 / one_step[i] for i in range(3))

            far = jax.vmap(fit.pose_error, (0, None))(probe_predictions[2 * D + 1 :], targets[-1])
            worse = whitened(far) >= whitened(r0) + c.range_margin  # NaN: False
            located = worse[:D] & worse[D:]
            # coefficients of one contact are located together: a step that locates one
            # locates the others (a column masked out of a correlated pair holds it at the
            # linearisation point, and the other absorbs its error; docs/learner.md
            # section 14)
            for group in getattr(self.model, "contact_groups", ()):
                together = jnp.any(located[jnp.array(group)])
                located = located.at[jnp.array(group)].set(together)
        else:
            located = jnp.ones((D,), bool)
        r0 = jnp.where(finite, r0, 0.0)
        keep = jnp.where(conflict, 0.0, c.evidence_forgetting)
        residual_ss = keep * state.residual_ss + r0**2
        residual_count = keep * state.residual_count + finite.astype(float)
        residual_lag = keep * state.residual_lag + r0 * state.residual_prev
        updated = eqx.tree_at(
            lambda s: (s.residual_ss, s.residual_count, s.residual_lag),
            state,
            (residual_ss, residual_count, residual_lag),
        )
        # each step's evidence is whitened with the residual variance of its own time, so
        # that a later change of the variance (smaller residuals once the learned policy
        # drives smoothly) does not re-weight evidence gathered under other residuals
        # (docs/learner.md section 4); none until the variance rests on a few transitions
        variance_now = self._residual_variance(updated)
        counted = residual_count >= MIN_WHITENING_RESIDUALS
        whiten = jnp.where(counted, 1.0 / jnp.sqrt(variance_now), 0.0)
        J_white = J * whiten[:, None]
        r0_white = r0 * whiten

        def accumulate(information, gradient, products, trail, J_used, discard, root_weight=1.0):
            """The evidence with this step's (possibly masked) Jacobian: information and
            gradient forgotten through the excitation gate; the robust covariance's meat
            from this step's score J_c e_c (C, D) with the residual e at the updated
            estimate (the full Jacobian predicts it), its product with itself and with the
            kernel-weighted past scores, forgotten as the information is (squared: a weight
            w on a squared residual weighs its score product by w^2). ``root_weight`` (C,)
            is the square root of a weight per component on this step's squared residual
            (the innovation gate): it scales the step's Jacobian and residual alike."""
            J_used = J_used * jnp.asarray(root_weight)[..., None]
            r_used = r0_white * root_weight
            gate = forgetting_gate(
                information, J_used, c.evidence_forgetting, c.evidence_unexcited_rate
            )
            gate = jnp.where(discard, 0.0, gate)
            information = gate[:, None, None] * information + jnp.einsum(
                "cd,ce->cde", J_used, J_used
            )
            gradient = gate[:, None] * gradient + J_used * (J_used @ lin_center - r_used)[:, None]
            A_now, b_now = self._system(information, gradient)
            theta_now = fit.spd_inverse(A_now) @ b_now
            e = r0_white + sum(J_white[:, d] * (theta_now[d] - lin_center[d]) for d in range(D))
            products, trail = accumulate_scores(
                products, trail, J_used * (e * root_weight)[:, None], gate, c.score_correlation
            )
            return information, gradient, products, trail, gate

        information, gradient, score_products, score_trail, gate = accumulate(
            state.information,
            state.gradient,
            state.score_products,
            state.score_trail,
            J_white,
            conflict,
        )
        if c.range_test:
            # kept through a conflict: a step is located only where its linearisation point
            # is within the range factor of what the step itself prefers, so the far
            # linearisations that a conflict discards never entered it
            J_located = jnp.where(located[None, :], J_white, 0.0)
            changed = jnp.zeros((), bool)
            gated_run = state.gated_run
            if c.probe_after <= 0:
                weight = self._innovation_weight(state, J_located, r0_white, lin_center)
            else:  # static (probing): a change of ground
                # change_steps located steps in a row far outside what the located evidence
                # predicts: the ground under the wheels is not the one it was gathered on;
                # it starts again from this step, in full
                weight, far = self._innovation_weight(
                    state, J_located, r0_white, lin_center, with_far=True
                )
                changed = state.gated_run >= c.change_steps
                weight = jnp.where(changed, 1.0, weight)
                counts = jnp.any(located) & finite & counted
                gated_run = jnp.where(
                    changed, 0.0, jnp.where(counts, jnp.where(far, gated_run + 1.0, 0.0), gated_run)
                )
            located_evidence = accumulate(
                state.located_information,
                state.located_gradient,
                state.located_products,
                state.located_trail,
                J_located,
                changed,
                weight,
            )
        else:  # every step located: the same evidence
            located_evidence = (information, gradient, score_products, score_trail, gate)
            gated_run, changed = state.gated_run, jnp.zeros((), bool)
        # a step counts towards the interval's degrees of freedom only if it added evidence
        located_count, located_kernel, located_count_trail = accumulate_count(
            state.located_count,
            state.located_kernel,
            state.located_count_trail,
            (located & finite & counted).astype(float),
            jnp.max(located_evidence[-1]),
            c.score_correlation,
        )
        located_evidence = located_evidence[:-1]
        updated = eqx.tree_at(
            lambda s: (
                s.information,
                s.gradient,
                s.score_products,
                s.score_trail,
                s.located_information,
                s.located_gradient,
                s.located_products,
                s.located_trail,
                s.located_count,
                s.located_kernel,
                s.located_count_trail,
            ),
            updated,
            (information, gradient, score_products, score_trail)
            + tuple(located_evidence)
            + (located_count, located_kernel, located_count_trail),
        )

        # model-based velocity at this step (the learned model's one-step prediction; also
        # from a transition that is no evidence, so that the next one starts from it)
        model_velocity = jnp.where(
            predicted, predicted_now[jnp.array([2, 3, 5])], estimate[jnp.array([2, 3, 5])]
        )
        velocities = velocities.at[-1].set(model_velocity)
        if use_chains:  # out of the velocity trap: the challenger's own velocities
            velocities = jnp.where(trapped, chain_history[challenger], velocities)
        learner_state_vec = jnp.stack(
            [pose[0], pose[1], model_velocity[0], model_velocity[1], pose[2], model_velocity[2]]
        )

        # smoothed one-step position prediction error of the best model [m]
        alpha = jnp.clip(ctx.dt / c.smoothing_time, 0.0, 1.0)
        step_error = jnp.sqrt(r0[0] ** 2 + r0[1] ** 2)

        def smooth(old, new, ok):
            updated = jnp.where(jnp.isfinite(old), old + alpha * (new - old), new)
            return jnp.where(ok, updated, old)

        prediction_error = smooth(state.prediction_error, step_error, finite)

        # 3. control population: roll the learned model n steps ahead
        estimates = self.estimates(eqx.tree_at(lambda s: s.dynamics, updated, dyn_state))
        theta_model = estimates.value
        obs_learner = observe(
            self.track,
            learner_state_vec,
            self.desired_speed,
            self.look_ahead,
            ctx.slope,
            ctx.vehicle.cg_to_rear,
        )

        # start states: this step and the last few, with the model-based velocities
        S = c.control_starts
        recent = jnp.concatenate(
            [poses[-S:, :2], velocities[-S:, :2], poses[-S:, 2:], velocities[-S:, 2:]], axis=1
        )
        recent = recent.at[-1].set(learner_state_vec)
        recent = jnp.where(valid[-S:, None], recent, learner_state_vec)

        compare = c.fallback_rule == "compare"
        # the start states' observations and reference waypoints, once for all candidates
        origins = fit.rollout_origins(
            self.track,
            recent,
            self.desired_speed,
            self.look_ahead,
            c.control_horizon,
            self.control_context,
        )

        def control_fitness(theta_k, use_baseline=False):
            return fit.control_fitness(
                self.model,
                self.control_context,
                self.policy,
                theta_model,
                theta_k,
                recent,
                self.track,
                self.desired_speed,
                self.look_ahead,
                c.control_horizon,
                c.tracking_weights,
                c.gain_weights,
                self.baseline if compare else None,
                use_baseline,
                origins,
            )

        if compare:
            # the baseline rides along as one more row of the candidates' rollouts
            members = state.control.members
            rows = jnp.concatenate([members, jnp.zeros_like(members[:1])])
            flags = jnp.arange(rows.shape[0]) == members.shape[0]
            scores = row_vmap(control_fitness, (0, 0))(rows, flags)
            candidate_scores, baseline_tracking = scores[:-1], jnp.sqrt(scores[-1])
        else:
            candidate_scores = row_vmap(control_fitness, (0,))(state.control.members)
            baseline_tracking = jnp.asarray(jnp.nan)
        ctrl_state = self.control_population.tell(state.control, candidate_scores)
        theta_k = ctrl_state.best
        # the acting gains follow the GA's best through a first-order filter (time constant
        # gain_smoothing_time; 0: the best acts directly, the paper's)
        beta = jnp.clip(ctx.dt / jnp.maximum(c.gain_smoothing_time, 1e-9), 0.0, 1.0)
        previous = state.acting_gains
        acting_gains = jnp.where(
            (c.gain_smoothing_time > 0)
            & jnp.all(jnp.isfinite(previous))
            & jnp.all(jnp.isfinite(theta_k)),
            previous + beta * (theta_k - previous),
            theta_k,
        )
        tracking_now = jnp.sqrt(
            jnp.maximum(ctrl_state.best_fitness - jnp.sum(c.gain_weights * theta_k**2), 0.0)
        )
        tracking_error = smooth(state.tracking_error, tracking_now, jnp.isfinite(tracking_now))

        # 4. who acts
        ready = (time >= c.min_learning_time) & (prediction_error < c.switch_prediction_error)
        ready &= tracking_error < c.switch_tracking_error
        off_track = jnp.abs(observation.distance) > c.fallback_distance
        if compare:
            learned_better = tracking_now < baseline_tracking
            off_track &= ~learned_better
            resume = (
                ~jnp.isnan(state.first_switch_time)
                & (prediction_error < c.switch_prediction_error)
                & learned_better
            )
            ready |= resume
        fallback = (prediction_error > c.fallback_prediction_error) | off_track
        # the stall fallback: a policy scored over the control horizon alone can prefer
        # standing still (where any move slides) to driving on; the baseline drives the
        # rover off such a spot before the learned policy may act again
        beta_stall = jnp.clip(ctx.dt / jnp.maximum(c.stall_time, 1e-9), 0.0, 1.0)
        forward = self.desired_speed - observation.speed_error
        forward_speed = jnp.where(
            jnp.isfinite(forward),
            state.forward_speed + beta_stall * (forward - state.forward_speed),
            state.forward_speed,
        )
        parked = (
            (c.stall_time > 0)
            & state.learned_active
            & (forward_speed < c.stall_speed * self.desired_speed)
        )
        stall_hold = jnp.where(parked, c.stall_time, jnp.maximum(state.stall_hold - ctx.dt, 0.0))
        forward_speed = jnp.where(parked, jnp.asarray(self.desired_speed, float), forward_speed)
        stalled = stall_hold > 0.5 * ctx.dt  # float rounding of the countdown
        fallback |= stalled
        probe_clock, probe_hold = state.probe_clock, state.probe_hold
        probing, identified = jnp.zeros((), bool), state.identified
        if c.probe_after > 0:  # static: off, nothing of it is compiled
            # a coefficient reported identifiable (now, or earlier in the drive: its evidence
            # started again on other ground) that no step has located for probe_after: the
            # baseline's wheel-rate steps make the wheels slip again
            identified = identified | estimates.identifiable
            probe_clock = jnp.where(located & finite, 0.0, probe_clock + ctx.dt)
            stale = jnp.any(identified & (probe_clock >= c.probe_after))
            start = state.learned_active & stale & (probe_hold <= 0.5 * ctx.dt)
            probe_hold = jnp.where(start, c.probe_time, jnp.maximum(probe_hold - ctx.dt, 0.0))
            probe_clock = jnp.where(start, 0.0, probe_clock)
            probing = probe_hold > 0.5 * ctx.dt
            fallback |= probing
        active = jnp.where(state.learned_active, ~fallback, ready & ~fallback)
        learned_action = self.policy.action(acting_gains, obs_learner)
        baseline_action = baseline_policy(self.baseline, observation)
        if c.excitation > 0:  # static: off, nothing of it is compiled
            sign = 1.0 - 2.0 * (state.steps % 2).astype(baseline_action.dtype)
            baseline_action = baseline_action.at[1].add(c.excitation * sign)
        action = jnp.where(
            active & jnp.all(jnp.isfinite(learned_action)), learned_action, baseline_action
        )
        acted = jnp.where(active, LEARNED, BASELINE).astype(jnp.int32)
        commanded = ctx.vehicle.clip_action(action)
        switched = active != state.learned_active
        first_switch = jnp.where(
            jnp.isnan(state.first_switch_time) & active,
            jnp.asarray(time, float),
            state.first_switch_time,
        )

        # 5. next generations
        features = _shift(state.features, self.policy.features(obs_learner))
        new_actions = _shift(actions, commanded)
        K_inverse = fit.inverse_model(
            features[-c.inverse_window :],
            new_actions[-c.inverse_window :],
            valid[-c.inverse_window :],
        )
        injected_control = self.policy.from_matrix(K_inverse)[None]
        random_member = operators.uniform_member(key_r, self.model.lower, self.model.upper)
        if use_chains:
            if c.line_challengers:
                random_member = jnp.where(nudged, challengers[liner], random_member)
            random_member = jnp.where(trapped, challengers[challenger], random_member)
        injected_dyn = random_member[None]
        if c.inject_estimate:
            injected_dyn = jnp.concatenate([injected_dyn, estimates.value[None]], axis=0)
        next_dyn = self.dynamics_population.ask(key_d, dyn_state, injected_dyn)
        next_ctrl = self.control_population.ask(key_c, ctrl_state, injected_control)

        # further generations on the same data (generations_per_step > 1), as a loop: its
        # body compiled once, not once per generation
        def generation(_, carry):
            key, next_dyn, next_ctrl, injected_dyn = carry
            key, key_d, key_c, key_r = jax.random.split(key, 4)
            evaluated = self.dynamics_population.tell(next_dyn, evaluate_members(next_dyn.members))
            injected_dyn = injected_dyn.at[0].set(
                operators.uniform_member(key_r, self.model.lower, self.model.upper)
            )
            next_dyn = self.dynamics_population.ask(key_d, evaluated, injected_dyn)
            evaluated = self.control_population.tell(
                next_ctrl, jax.vmap(control_fitness)(next_ctrl.members)
            )
            next_ctrl = self.control_population.ask(key_c, evaluated, injected_control)
            return key, next_dyn, next_ctrl, injected_dyn

        if c.generations_per_step > 1:
            key, next_dyn, next_ctrl, _ = jax.lax.fori_loop(
                0, c.generations_per_step - 1, generation, (key, next_dyn, next_ctrl, injected_dyn)
            )

        new_state = LearnerState(
            key=key,
            dynamics=next_dyn,
            control=next_ctrl,
            poses=poses,
            velocities=velocities,
            actions=new_actions,
            periods=periods,
            features=features,
            valid=valid,
            estimate_history=history,
            information=information,
            gradient=gradient,
            residual_ss=residual_ss,
            residual_count=residual_count,
            residual_lag=residual_lag,
            residual_prev=r0,
            score_products=score_products,
            score_trail=score_trail,
            located_information=updated.located_information,
            located_gradient=updated.located_gradient,
            located_products=updated.located_products,
            located_trail=updated.located_trail,
            located_count=located_count,
            located_kernel=located_kernel,
            located_count_trail=located_count_trail,
            prediction_error=prediction_error,
            tracking_error=tracking_error,
            learned_active=active,
            forward_speed=forward_speed,
            stall_hold=stall_hold,
            probe_clock=probe_clock,
            probe_hold=probe_hold,
            gated_run=gated_run,
            identified=identified,
            first_switch_time=first_switch,
            switches=state.switches + switched.astype(jnp.int32),
            steps=state.steps + 1,
            evidence_resets=state.evidence_resets + conflict.astype(jnp.int32),
            chain_velocities=chain_velocities,
            chain_error=chain_error,
            chain_history=chain_history,
            acting_gains=acting_gains,
            probe_center=theta_prev,
            probe_step=step_size,
            probe_first_leg=probe_first_leg,
        )
        info = LearnerInfo(
            acted=acted,
            model_best=theta_best,
            estimates=estimates,
            gains=theta_k,
            acting_gains=acting_gains,
            prediction_error=prediction_error,
            tracking_error=tracking_error,
            learned_tracking=tracking_now,
            baseline_tracking=baseline_tracking,
            dynamics_fitness=dyn_state.best_fitness,
            control_fitness=ctrl_state.best_fitness,
            evidence_reset=conflict,
            velocity_reset=trapped,
            located=located & finite,
            stalled=stalled,
            probing=probing,
            ground_changed=changed,
        )
        return new_state, action, info

    # -------------------------------------------------------------- printing
    def model_equations(self, state: LearnerState) -> str:
        """The learned model as physics, with intervals and identifiability, and the gain
        matrix that acts (the control population's best unless ``gain_smoothing_time``)
        with named rows and columns."""
        est = self.estimates(state)
        return (
            self.model.equations(est.value, est.low, est.high, est.identifiable)
            + "\n"
            + self.policy.equations(
                jnp.where(
                    jnp.all(jnp.isfinite(state.acting_gains)),
                    state.acting_gains,
                    state.control.best,
                )
            )
        )


class OnlineLearner(eqx.Module):
    """The learner as a rover runs it: raw pose measurements in, actions out, once per
    control period, from ordinary Python. Holds the estimator settings; the estimator
    and observation code are the closed loop's, so the numbers are the batch numbers.

    ``init(key, measurement) -> state`` and
    ``step(state, measurement, time) -> (state, action, info)``; call ``step`` through
    ``equinox.filter_jit`` (or :meth:`compiled_step`).
    """

    learner: Learner
    scenario: Scenario

    def compiled_step(self):
        """``step`` compiled with the learner and scenario as constants: a call passes only
        the state, the measurement and the time (less dispatch work per control period
        than ``equinox.filter_jit(self.step)``, which flattens the whole learner).

        The time, ``applied`` and ``period`` go in as float32 whatever their Python or
        NumPy type, and a call that does not tell ``applied`` runs the program of one that
        does (with a NaN action, which the learner reads as not told: the same numbers), so
        a rover whose first override comes mid-drive does not stop to compile the step
        again. ``period`` shapes the program: tell it at every call or at none.
        ``ValueError`` naming the argument for a time that is not a finite number, and
        (as :meth:`step`) for a measurement or ``applied`` of the wrong shape.

        The state it returns, and its ``info``, are :class:`~terralearn._packing.PackedTree`
        s: each one buffer, bit for bit the tree (a call that passed the state's 55 arrays
        and the info's 22 in and out spent a third of the default step on them,
        ``docs/learner.md`` section 12). Pass the state back as it is; its fields, and the
        info's (``info.estimates``), read as the tree's (``state.unpack()`` gives the whole
        tree, NumPy arrays on the host); :meth:`save` takes either. A tree state (``init``'s,
        :meth:`restore`'s, an edited one) is packed on the way in."""
        dynamic, static = eqx.partition(self, eqx.is_array)
        untold = np.full(2, np.nan, np.float32) if takes(self.learner, "applied") else None

        @jax.jit
        def compiled(state, measurement, time, applied, period):
            online = eqx.combine(dynamic, static)
            state, action, info = online.step(state.unpack(), measurement, time, applied, period)
            return PackedTree.of(state), action, PackedTree.of(info)

        pack = jax.jit(PackedTree.of)

        def step(state, measurement, time, applied=None, period=None):
            applied = untold if applied is None else np.asarray(applied, np.float32)
            period = None if period is None else np.float32(period)  # NaN: scenario.dt
            if isinstance(measurement, (list, tuple)):  # one array, not a pytree of numbers
                measurement = np.asarray(measurement, np.float32)
            if not isinstance(state, PackedTree):
                state = pack(state)
            return compiled(state, measurement, _seconds("time", time), applied, period)

        step.compiled = compiled  # the jitted function (its cache: one program per signature)
        return step

    def save(self, path, state, time, metadata: dict | None = None) -> None:
        """Write ``state`` after the step at ``time`` [s] to ``path``, atomically, to resume
        after a restart (:mod:`terralearn.learn.checkpoint`; its header names the learned
        coefficients and gains)."""
        checkpoint.save(path, self, state, time, metadata)

    def restore(self, path):
        """``(state, time)`` saved by :meth:`save`: pass ``state`` to the next ``step``, at
        ``time`` plus one control period; the steps give the numbers of an uninterrupted
        run. ``ValueError`` naming the file where it is not a state of this learner's
        layout (another model structure, population sizes, window or horizons)."""
        state, time, _ = checkpoint.load(path, self)
        return state, time

    def warm_started(self, path, evidence: bool = False) -> OnlineLearner:
        """This online learner, starting from the knowledge saved in ``path`` by
        :meth:`save` (:meth:`Learner.warm_started`, ``evidence`` as there): the next day's
        drive, with a fresh estimator, histories and key."""
        state, _ = self.restore(path)
        learner = self.learner.warm_started(state[1], evidence)
        return eqx.tree_at(lambda online: online.learner, self, learner)

    def init(self, key: Key, measurement):
        _check_shape("measurement", measurement, (3,), "a pose [x, y, psi]")
        key_controller, _ = jax.random.split(key)
        est = sensing.init(self.scenario.estimator, measurement)
        obs = self._observe(est.mean)
        # strong types throughout: a step returns strongly typed arrays, so a weakly typed
        # initial state (from Python scalars such as ``jnp.inf``) would make the second call
        # compile the whole step a second time
        return jax.tree.map(_strong, (est, self.learner.init(key_controller, obs)))

    def _observe(self, estimate):
        sc = self.scenario
        return observe(
            sc.track,
            estimate,
            sc.desired_speed,
            sc.look_ahead,
            sc.terrain.slope,
            sc.vehicle.cg_to_rear,
        )

    def step(self, state, measurement, time, applied=None, period=None):
        """One control period from a raw pose ``measurement`` ``[x, y, psi]`` (NaN where a
        reading is missing, or for a period the rover's loop missed: the period is then no
        evidence for the learner, which still acts on the estimator's prediction);
        ``applied``: what the rover actually held over the period that ends now, where it
        may differ from the action returned at the previous step (:meth:`Learner.step`);
        ``period``: that period's duration [s] by the rover's clock, where its loop does not
        keep ``scenario.dt`` exactly (the estimator predicts over it and the learner's model
        integrates over it; ``None``: ``scenario.dt``). ``ValueError`` naming the argument
        where ``measurement`` is not of shape ``(3,)`` or ``applied`` not of ``(2,)``."""
        # shapes are static: checked once, as the step is traced (a pose of two or four
        # numbers would otherwise run, read with JAX's clamped indexing)
        _check_shape("measurement", measurement, (3,), "a pose [x, y, psi]")
        if applied is not None:
            _check_shape("applied", applied, (2,), "an action [steer, wheel_rate]")
        est, learner_state = state
        dt = self.scenario.dt
        if period is not None:
            period = jnp.asarray(period, float)
            dt = _period_or(period, dt)
        est = jax.lax.cond(
            time == 0,
            lambda: est,
            lambda: sensing.update(self.scenario.estimator, est, measurement, dt),
        )
        # any closed-loop controller may be wrapped (the baseline, the network): only the
        # learner takes what was applied, and whether this period was measured (all three
        # pose components finite; the estimator predicts through a missing one)
        told = {}
        if applied is not None and takes(self.learner, "applied"):
            told["applied"] = applied
        if takes(self.learner, "measured"):
            told["measured"] = jnp.all(jnp.isfinite(jnp.asarray(measurement)))
        if period is not None and takes(self.learner, "period"):
            told["period"] = period
        learner_state, action, info = self.learner.step(
            learner_state, self._observe(est.mean), time, **told
        )
        return (est, learner_state), self.scenario.vehicle.clip_action(action), info
