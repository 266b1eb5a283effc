"""Shape-typed aliases used across terralearn (jaxtyping)."""

from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

#: Truth/estimated state ``s = [x, y, vx, vy, psi, omega]`` in the plane frame
#: ([m], [m], [m/s], [m/s], [rad], [rad/s]).
State = Float[Array, "6"]
#: Action ``a = [phi, omega_w]``: steering angle [rad], wheel rate [rad/s].
Action = Float[Array, "2"]
#: Pose measurement ``[x, y, psi]`` ([m], [m], [rad]); NaN marks a missing component.
Measurement = Float[Array, "3"]
#: Per-contact quantities, ordered (rear longitudinal, rear lateral, front longitudinal,
#: front lateral).
Contacts = Float[Array, "4"]
ContactFlags = Bool[Array, "4"]
Point = Float[Array, "2"]
Scalar = Float[Array, ""]
Key = PRNGKeyArray

__all__ = [
    "Action",
    "ContactFlags",
    "Contacts",
    "Int",
    "Key",
    "Measurement",
    "Point",
    "Scalar",
    "State",
]
