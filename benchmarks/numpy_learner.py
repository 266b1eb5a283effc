"""A straightforward NumPy implementation of one learner step, for the latency comparison
of ``benchmarks/latency.py`` (issue 6: "beside a straightforward NumPy implementation of
the same learner step").

It does the same work per control period as :class:`terralearn.learn.Learner` in the
paper's configuration (``LearnerConfig.paper()``): the Kalman filter update and the
observation; the central-difference probes of the evidence (``2 D + 1`` chains of two
one-period model predictions, 100 Moreau substeps each); Eq. 4 for every dynamics member
from the estimate one step back; the
Gauss-Newton evidence and the intervals; Eq. 7 for every control member (closed-loop
rollouts of ``n`` periods with the model's 20-substep stepper and the observation
recomputed); ranking, Gaussian-rank selection, blend crossover, mutation, elites and
injection (uniform member; the Eqs. 8-10 inverse model); switching. Everything is
vectorised over population members with NumPy (float64), the way one would write it
without JAX. Random draws come from ``numpy.random.Generator``, so the numbers differ
from the JAX learner's; the model prediction and the fitness are tested equal to
terralearn's (``tests/test_numpy_learner.py``).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import t as t_dist

from terralearn.learn import Learner, LearnerConfig
from terralearn.scenario import Scenario


def wrap(angle):
    return (angle + np.pi) % (2 * np.pi) - np.pi


class Model:
    """The Appendix model with ``theta = [mu_s, mu_w]`` per row, vectorised over rows."""

    def __init__(self, scenario: Scenario, substeps: int, sweeps: int = 4):
        v = scenario.vehicle
        self.m, self.inertia = float(v.mass), float(v.inertia)
        self.a, self.b = float(v.cg_to_rear), float(v.cg_to_front)
        self.r_w, self.h_cg = float(v.wheel_radius), float(v.cg_height)
        self.g = float(scenario.gravity)
        self.slope = float(scenario.terrain.slope)
        self.dt = float(scenario.dt)
        self.substeps, self.sweeps = substeps, sweeps
        self.max_steer, self.max_rate = float(v.max_steer), float(v.max_wheel_rate)

    def predict(self, theta, state, action):
        """One control period for every row: ``theta (N, 2)``, ``state (N, 6)``,
        ``action (N, 2)`` -> ``(N, 6)``; translation invariant (from the origin)."""
        n = state.shape[0]
        mu_s, mu_w = theta[:, 0], theta[:, 1]
        vx, vy, psi, omega = (
            state[:, 2].copy(),
            state[:, 3].copy(),
            state[:, 4].copy(),
            state[:, 5].copy(),
        )
        x = np.zeros(n)
        y = np.zeros(n)
        h = self.dt / self.substeps
        cos_phi, sin_phi = np.cos(action[:, 0]), np.sin(action[:, 0])
        rim = self.r_w * action[:, 1]
        mu = np.stack([mu_w, mu_s, mu_w, mu_s])
        v_rim = np.stack([rim, np.zeros(n), rim, np.zeros(n)])
        sigma = np.zeros((4, n))
        c, s = np.cos(psi), np.sin(psi)
        m, inertia, a, b = self.m, self.inertia, self.a, self.b
        weight_normal = m * self.g * math.cos(self.slope)
        gravity_y = m * self.g * math.sin(self.slope)
        for _ in range(self.substeps):
            front = np.clip(
                (a * weight_normal - self.h_cg * gravity_y * s) / (a + b), 0.0, weight_normal
            )
            rear = weight_normal - front
            bound = mu * np.stack([rear, rear, front, front])
            cw, sw = c * cos_phi - s * sin_phi, s * cos_phi + c * sin_phi
            J = np.stack(
                [
                    np.stack([c, s, np.zeros(n)]),
                    np.stack([-s, c, np.full(n, -a)]),
                    np.stack([cw, sw, b * sin_phi]),
                    np.stack([-sw, cw, b * cos_phi]),
                ]
            )  # (4, 3, N)
            H = np.einsum("in,ipn,iqn->npq", mu * h, J, J)
            H[:, 0, 0] += m
            H[:, 1, 1] += m
            H[:, 2, 2] += inertia
            rhs = np.stack([m * vx, m * vy - h * gravity_y, inertia * omega]).T
            rhs += np.einsum("in,ipn->np", h * mu * v_rim, J)
            H_inv = np.linalg.inv(H)
            u_v = np.einsum("npq,nq->np", H_inv, rhs)
            G = h * np.einsum("npq,iqn->inp", H_inv, J)  # (4, N, 3)
            W = np.einsum("ipn,jnp->nij", J, G)
            w_v = np.einsum("ipn,np->in", J, u_v) - v_rim
            for _ in range(self.sweeps):
                for i in range(4):
                    residual = w_v[i] + np.einsum("nj,jn->n", W[:, i, :], sigma)
                    sigma[i] = np.clip(sigma[i] - residual / W[:, i, i], -bound[i], bound[i])
            u = u_v + np.einsum("in,inp->np", sigma, G)
            # the trapezoidal pose update of terralearn's stepper (its default)
            t = h / 2 * (omega + u[:, 2])
            x, y, psi = x + h / 2 * (vx + u[:, 0]), y + h / 2 * (vy + u[:, 1]), psi + t
            vx, vy, omega = u[:, 0], u[:, 1], u[:, 2]
            t2 = t * t
            cos_t, sin_t = 1.0 - t2 / 2.0 + t2 * t2 / 24.0, t * (1.0 - t2 / 6.0)
            c, s = c * cos_t - s * sin_t, s * cos_t + c * sin_t
        out = np.stack([x, y, vx, vy, psi, omega], axis=1)
        out[:, :2] += state[:, :2]
        return out

    def clip(self, action):
        action = np.where(np.isfinite(action), action, 0.0)
        limits = np.array([self.max_steer, self.max_rate])
        return np.clip(action, -limits, limits)


class Track:
    def __init__(self, scenario: Scenario):
        self.points = np.asarray(scenario.track.points, float)
        self.arc = np.asarray(scenario.track.arc, float)
        self.start = self.points
        self.delta = np.roll(self.points, -1, axis=0) - self.points
        self.seg_len = self.arc[1:] - self.arc[:-1]
        self.length = float(self.arc[-1])

    def nearest(self, position):
        """Nearest points for positions ``(N, 2)``: point, arc, tangent, signed distance."""
        rel = position[:, None, :] - self.start[None]
        t = np.clip(np.sum(rel * self.delta[None], axis=2) / self.seg_len**2, 0.0, 1.0)
        proj = self.start[None] + t[..., None] * self.delta[None]
        dist2 = np.sum((position[:, None, :] - proj) ** 2, axis=2)
        i = np.argmin(dist2, axis=1)
        rows = np.arange(position.shape[0])
        tangent = self.delta[i] / self.seg_len[i, None]
        offset = position - proj[rows, i]
        side = tangent[:, 0] * offset[:, 1] - tangent[:, 1] * offset[:, 0]
        distance = np.sqrt(dist2[rows, i])
        arc = np.mod(self.arc[i] + t[rows, i] * self.seg_len[i], self.length)
        return proj[rows, i], arc, tangent, np.where(side >= 0, distance, -distance)

    def point_at(self, arc):
        s = np.mod(arc, self.length)
        i = np.clip(np.searchsorted(self.arc, s, side="right") - 1, 0, self.start.shape[0] - 1)
        t = (s - self.arc[i]) / self.seg_len[i]
        return self.start[i] + t[:, None] * self.delta[i]


class NumpyLearner:
    """The paper-configuration learner step in NumPy (see the module docstring)."""

    def __init__(self, scenario: Scenario, config: LearnerConfig | None = None, seed: int = 0):
        c = config or LearnerConfig.paper()
        self.c = c
        self.rng = np.random.default_rng(seed)
        # the learner's model numerics (its substeps and sweeps, LearnerConfig.model_sweeps)
        numerics = Learner.for_scenario(scenario, c).context.stepper
        self.model = Model(scenario, numerics.substeps, numerics.sweeps)
        self.control_model = Model(scenario, c.control_substeps, numerics.sweeps)
        self.track = Track(scenario)
        self.v_d = float(scenario.desired_speed)
        self.l_d = float(scenario.look_ahead)
        self.slope = float(scenario.terrain.slope)
        self.dt = float(scenario.dt)
        self.lower_d, self.upper_d = np.zeros(2), np.full(2, 20.0)
        self.lower_k, self.upper_k = np.full(6, -20.0), np.full(6, 20.0)
        self.w_s = np.asarray(c.state_weights, float)
        self.w_r = np.asarray(c.tracking_weights, float)
        self.w_k = np.asarray(c.gain_weights, float)
        kf = scenario.estimator
        self.r2 = np.array(
            [float(kf.noise.position_std) ** 2] * 2 + [float(kf.noise.heading_std) ** 2]
        )
        self.q = np.array([float(kf.acceleration_psd)] * 2 + [float(kf.yaw_acceleration_psd)])
        self.v0 = float(kf.initial_velocity_std) ** 2
        H = max(c.window, c.inverse_window, c.dynamics_horizon) + 1
        self.H = H
        self.dyn = self.rng.uniform(self.lower_d, self.upper_d, (c.dynamics_size, 2))
        self.dyn_fit = np.full(c.dynamics_size, np.inf)
        self.ctrl = self.rng.uniform(self.lower_k, self.upper_k, (c.control_size, 6))
        self.ctrl_fit = np.full(c.control_size, np.inf)
        self.history = np.zeros((H, 6))
        self.velocities = np.zeros((H, 3))
        self.actions = np.zeros((H, 2))
        self.features = np.zeros((H, 3))
        self.valid = np.zeros(H, bool)
        self.information = np.zeros((3, 2, 2))
        self.gradient = np.zeros((3, 2))
        self.residual_ss = np.zeros(3)
        self.residual_count = 0.0
        self.located_count = 0.0
        self.residual_lag = np.zeros(3)
        self.residual_prev = np.zeros(3)
        self.score_products = np.zeros((3, 2, 3, 2))
        self.score_trail = np.zeros((3, 2))
        self.prediction_error = np.inf
        self.tracking_error = np.inf
        self.active = False
        self.mean = None
        self.cov = None

    # ---------------------------------------------------------------- estimator
    def _estimate(self, z):
        if self.mean is None:
            self.mean = np.zeros(6)
            self.mean[[0, 1, 4]] = z
            self.cov = np.diag([self.r2[0], self.r2[1], self.v0, self.v0, self.r2[2], self.v0])
            return self.mean
        F = np.eye(6)
        Q = np.zeros((6, 6))
        dt = self.dt
        for i, (p, v) in enumerate(((0, 2), (1, 3), (4, 5))):
            F[p, v] = dt
            q = self.q[i]
            Q[p, p], Q[p, v], Q[v, p], Q[v, v] = q * dt**3 / 3, q * dt**2 / 2, q * dt**2 / 2, q * dt
        mean, cov = F @ self.mean, F @ self.cov @ F.T + Q
        for i, p in enumerate((0, 1, 4)):
            innovation = z[i] - mean[p]
            if p == 4:
                innovation = wrap(innovation)
            gain = cov[:, p] / (cov[p, p] + self.r2[i])
            mean = mean + gain * innovation
            cov = cov - np.outer(gain, cov[p])
        self.mean, self.cov = mean, 0.5 * (cov + cov.T)
        return mean

    def _observe(self, states):
        """alpha, speed error, distance for states ``(N, 6)``."""
        psi = states[:, 4]
        b1 = np.stack([np.cos(psi), np.sin(psi)], axis=1)
        rear = states[:, :2] - self.model.a * b1
        _, arc, _, _ = self.track.nearest(rear)
        target = self.track.point_at(arc + self.l_d)
        to_target = target - rear
        alpha = wrap(np.arctan2(to_target[:, 1], to_target[:, 0]) - psi)
        _, _, _, distance = self.track.nearest(states[:, :2])
        return alpha, self.v_d - np.sum(states[:, 2:4] * b1, axis=1), distance

    # ---------------------------------------------------------------- GA
    def _ask(self, members, fitness, lower, upper, injected):
        c = self.c
        order = np.argsort(np.where(np.isnan(fitness), np.inf, fitness), kind="stable")
        elite = members[order[: c.elite]]
        children_n = members.shape[0] - c.elite - injected.shape[0]
        weights = np.exp(-0.5 * np.arange(members.shape[0]) ** 2)
        pairs = order[self.rng.choice(members.shape[0], (children_n, 2), p=weights / weights.sum())]
        mix = self.rng.uniform(size=(children_n, members.shape[1]))
        blend = members[pairs[:, 0]] + mix * (members[pairs[:, 1]] - members[pairs[:, 0]])
        do = self.rng.uniform(size=(children_n, 1)) < c.crossover_rate
        children = np.where(do, blend, members[pairs[:, 0]])
        scale = np.maximum(np.std(elite, axis=0), 1e-4 * (upper - lower))
        children = np.clip(children + scale * self.rng.normal(size=children.shape), lower, upper)
        return np.concatenate([elite, children, np.clip(injected, lower, upper)])

    # ---------------------------------------------------------------- the step
    def step(self, z, time):
        c = self.c
        est = self._estimate(np.asarray(z, float))
        self.history = np.roll(self.history, -1, axis=0)
        self.history[-1] = est
        self.velocities = np.roll(self.velocities, -1, axis=0)
        self.velocities[-1] = est[[2, 3, 5]]
        self.valid = np.roll(self.valid, -1)
        self.valid[-1] = True
        W, P = c.window, c.dynamics_size
        applied_to = self.actions[1:]
        chain = self.history.copy()
        chain[:, [2, 3, 5]] = self.velocities
        best = self.dyn[np.argmin(self.dyn_fit)] if np.isfinite(self.dyn_fit).any() else self.dyn[0]
        step_size = 1e-2 * np.maximum(np.abs(best), 0.1)
        probes = best + np.concatenate([np.zeros((1, 2)), np.diag(step_size), -np.diag(step_size)])
        # the window predictions of the members feed only the window fitness; Eq. 4 (the
        # paper's) needs none, so, as in terralearn, only the evidence probes are chained
        M = 0 if c.fitness == "paper" else P
        thetas = np.concatenate([np.repeat(self.dyn[:M], W, axis=0), probes])
        first_start = np.concatenate(
            [np.tile(chain[-W - 2 : -2], (M, 1)), np.repeat(chain[-3:-2], 5, 0)]
        )
        first_action = np.concatenate(
            [np.tile(applied_to[-W - 1 : -1], (M, 1)), np.repeat(applied_to[-2:-1], 5, 0)]
        )
        first = self.model.predict(thetas, first_start, first_action)
        second_start = np.concatenate(
            [np.tile(self.history[-W - 1 : -1], (M, 1)), np.repeat(self.history[-2:-1], 5, 0)]
        )
        second_start[:, [2, 3, 5]] = np.where(
            np.isfinite(first[:, [2, 3, 5]]), first[:, [2, 3, 5]], second_start[:, [2, 3, 5]]
        )
        second_action = np.concatenate(
            [np.tile(applied_to[-W:], (M, 1)), np.repeat(applied_to[-1:], 5, 0)]
        )
        predictions = self.model.predict(thetas, second_start, second_action)
        # Eq. 4 (m = 1): from the estimate one step back with the applied action
        paper = self.model.predict(
            self.dyn, np.repeat(self.history[-2:-1], P, 0), np.repeat(applied_to[-1:], P, 0)
        )
        err = est[None] - paper
        err[:, 4] = wrap(err[:, 4])
        q = np.sum(self.w_s * err**2, axis=1) if self.valid[-2] else np.zeros(P)
        self.dyn_fit = np.where(np.isfinite(q), q, np.inf)
        theta_best = self.dyn[np.argmin(self.dyn_fit)]
        # evidence on the newest transition
        probe = predictions[M * W :]
        target = est[[0, 1, 4]]
        r = target[None] - probe[:, [0, 1, 4]]
        r[:, 2] = wrap(r[:, 2])
        has = self.valid[-2]
        J = ((r[1:3] - r[3:5]) / (2 * step_size[:, None])).T
        r0 = r[0]
        if not (has and np.all(np.isfinite(J)) and np.all(np.isfinite(r0))):
            J, r0, finite = np.zeros((3, 2)), np.zeros(3), False
        else:
            finite = True
        keep = c.evidence_forgetting
        self.residual_ss = keep * self.residual_ss + r0**2
        self.residual_count = keep * self.residual_count + float(finite)
        self.residual_lag = keep * self.residual_lag + r0 * self.residual_prev
        self.residual_prev = r0
        variance = np.maximum(
            self.residual_ss / max(max(self.residual_count, 1.0) - 2, 1.0), [1e-10, 1e-10, 1e-11]
        )
        rho = np.clip(self.residual_lag / np.maximum(self.residual_ss, 1e-30), 0.0, 0.95)
        variance = variance * (1 + rho) / (1 - rho)
        # the step's evidence whitened with the variance of its own time
        counted = self.residual_count >= 5
        whiten = 1 / np.sqrt(variance) if counted else np.zeros(3)
        J, r0w = J * whiten[:, None], r0 * whiten
        old_info = np.trace(self.information, axis1=1, axis2=2)
        excitation = np.clip(np.sum(J * J, axis=1) / np.maximum((1 - keep) * old_info, 1e-30), 0, 1)
        gate = 1.0 - (1.0 - keep) * np.maximum(excitation, c.evidence_unexcited_rate)
        self.information = gate[:, None, None] * self.information + np.einsum("cd,ce->cde", J, J)
        self.gradient = gate[:, None] * self.gradient + J * (J @ best - r0w)[:, None]
        span = self.upper_d - self.lower_d
        A = np.sum(self.information, axis=0) + np.diag(1 / span**2)
        b = np.sum(self.gradient, axis=0) + (self.upper_d + self.lower_d) / 2 / span**2
        cov = np.linalg.inv(A)
        theta = cov @ b
        # robust (sandwich) covariance: scores at the updated estimate, exponential kernel
        score = J * (r0w + J @ (theta - best))[:, None]
        past = c.score_correlation * gate[:, None] * self.score_trail
        self.score_products = (
            np.einsum("c,e->ce", gate, gate)[:, None, :, None] * self.score_products
            + np.einsum("cd,ef->cdef", score, score)
            + np.einsum("cd,ef->cdef", score, past)
            + np.einsum("cd,ef->cdef", past, score)
        )
        self.score_trail = score + past
        meat = np.einsum("cdef->df", self.score_products)
        robust = np.diag(cov @ meat @ cov)
        # every step located (the paper configuration has no range test): Student's t with
        # the forgotten count of steps, less one, as degrees of freedom
        self.located_count = np.max(gate) * self.located_count + float(finite and counted)
        dof = self.located_count - 1.0
        quantile = np.inf if dof < 1 else (1.96 if dof >= 65 else t_dist.ppf(0.975, np.floor(dof)))
        half = quantile * np.sqrt(np.maximum(np.maximum(np.diag(cov), robust), 0))
        inside = (theta >= self.lower_d) & (theta <= self.upper_d)
        identifiable = inside & (half <= c.identifiable_rel_width * np.maximum(np.abs(theta), 1e-3))
        theta_model = np.where(identifiable, theta, theta_best)
        model_velocity = probe[0, [2, 3, 5]] if finite else est[[2, 3, 5]]
        self.velocities[-1] = model_velocity
        learner_state = np.array([est[0], est[1], *model_velocity[:2], est[4], model_velocity[2]])
        alpha_smooth = min(self.dt / c.smoothing_time, 1.0)
        step_error = math.hypot(r0[0], r0[1])
        if finite:
            pe = self.prediction_error
            self.prediction_error = (
                step_error if not np.isfinite(pe) else pe + alpha_smooth * (step_error - pe)
            )
        # Eq. 7 for every control member: n periods of closed loop with the best model
        S = c.control_starts
        starts = np.repeat(learner_state[None], c.control_size * S, 0)
        members = np.repeat(self.ctrl, S, axis=0)
        state = starts
        for _ in range(c.control_horizon):
            alpha, dv, _ = self._observe(state)
            x = np.stack([alpha, dv, np.full_like(alpha, self.slope)], axis=1)
            action = self.control_model.clip(np.einsum("npq,nq->np", members.reshape(-1, 2, 3), x))
            state = self.control_model.predict(
                np.repeat(theta_model[None], state.shape[0], 0), state, action
            )
        _, arc, _, _ = self.track.nearest(starts[:, :2])
        reference = self.track.point_at(arc + self.v_d * c.control_horizon * self.dt)
        b1 = np.stack([np.cos(state[:, 4]), np.sin(state[:, 4])], axis=1)
        errors = np.stack(
            [
                reference[:, 0] - state[:, 0],
                reference[:, 1] - state[:, 1],
                self.v_d - np.sum(state[:, 2:4] * b1, axis=1),
            ],
            axis=1,
        )
        tracking = np.sum(self.w_r * errors**2, axis=1).reshape(c.control_size, S).mean(axis=1)
        fit = tracking + np.sum(self.w_k * self.ctrl**2, axis=1)
        self.ctrl_fit = np.where(np.isfinite(fit), fit, np.inf)
        k_best = self.ctrl[np.argmin(self.ctrl_fit)]
        tr = math.sqrt(max(self.ctrl_fit.min() - np.sum(self.w_k * k_best**2), 0.0))
        te = self.tracking_error
        self.tracking_error = tr if not np.isfinite(te) else te + alpha_smooth * (tr - te)
        # who acts
        alpha, dv, distance = self._observe(est[None])
        ready = time >= c.min_learning_time and self.prediction_error < c.switch_prediction_error
        ready = ready and self.tracking_error < c.switch_tracking_error
        fallback = (
            self.prediction_error > c.fallback_prediction_error
            or abs(distance[0]) > c.fallback_distance
        )
        self.active = (not fallback) if self.active else (ready and not fallback)
        la, ldv, _ = self._observe(learner_state[None])
        features = np.array([la[0], ldv[0], self.slope])
        learned = k_best.reshape(2, 3) @ features
        baseline = np.array(
            [
                math.atan(2 * (self.model.a + self.model.b) * math.sin(alpha[0]) / self.l_d),
                7.0 * dv[0],
            ]
        )
        action = learned if self.active and np.all(np.isfinite(learned)) else baseline
        applied = self.model.clip(action[None])[0]
        # next generations
        self.features = np.roll(self.features, -1, axis=0)
        self.features[-1] = features
        self.actions = np.roll(self.actions, -1, axis=0)
        self.actions[-1] = applied
        h = c.inverse_window
        X = np.where(self.valid[-h:, None], self.features[-h:], 0.0)
        Y = np.where(self.valid[-h:, None], self.actions[-h:], 0.0)
        K = np.linalg.solve(X.T @ X + 1e-6 * np.eye(3), X.T @ Y).T
        random_member = self.rng.uniform(self.lower_d, self.upper_d, (1, 2))
        self.dyn = self._ask(self.dyn, self.dyn_fit, self.lower_d, self.upper_d, random_member)
        self.dyn_fit = np.full(P, np.inf)
        self.ctrl = self._ask(self.ctrl, self.ctrl_fit, self.lower_k, self.upper_k, K.reshape(1, 6))
        return applied
