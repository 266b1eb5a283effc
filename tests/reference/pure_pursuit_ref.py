"""Independent NumPy pure pursuit (Eq. 12) and P speed control (Eq. 11)."""

import numpy as np


def nearest_arc(points, position):
    """Arc length of the nearest point on the closed polyline (brute force)."""
    nxt = np.roll(points, -1, axis=0)
    seg = nxt - points
    lengths = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    best, best_arc = np.inf, 0.0
    for i in range(len(points)):
        t = np.clip(np.dot(position - points[i], seg[i]) / lengths[i] ** 2, 0.0, 1.0)
        d = np.linalg.norm(position - (points[i] + t * seg[i]))
        if d < best:
            best, best_arc = d, cum[i] + t * lengths[i]
    return best_arc % cum[-1], cum


def point_at_arc(points, cum, arc):
    arc = arc % cum[-1]
    i = np.searchsorted(cum, arc, side="right") - 1
    nxt = points[(i + 1) % len(points)]
    t = (arc - cum[i]) / (cum[i + 1] - cum[i])
    return points[i] + t * (nxt - points[i])


def baseline_action(points, state, desired_speed, look_ahead, wheelbase, cg_to_rear, kp):
    x, y, vx, vy, psi, _ = state
    heading = np.array([np.cos(psi), np.sin(psi)])
    rear = np.array([x, y]) - cg_to_rear * heading
    arc, cum = nearest_arc(points, rear)
    target = point_at_arc(points, cum, arc + look_ahead)
    d = target - rear
    alpha = np.arctan2(d[1], d[0]) - psi
    alpha = (alpha + np.pi) % (2 * np.pi) - np.pi
    steer = np.arctan(2 * wheelbase * np.sin(alpha) / look_ahead)
    wheel = kp * (desired_speed - np.dot([vx, vy], heading))
    return np.array([steer, wheel])
