"""Energy-based swing-up and balance controllers, with an LQR catch near the upright equilibrium.

Each controller is a plain module ``state -> action`` for one of the built-in systems, written
from the physical model of that system (its constants are imported from
:mod:`sdec_trl.systems`):

- :class:`PendulumEnergyControl`: energy pumping (Astrom and Furuta, 2000, "Swinging up a
  pendulum by energy control", Automatica 36). With ``E = theta_dot^2 / 2 + (3g/2l) cos theta``
  the torque changes the energy at the rate ``dE/dt = (3 / m l^2) u theta_dot``, so
  ``u = sat(k (E* - E) sign(theta_dot))`` drives ``E`` to its upright value ``E* = 3g/2l``.
- :class:`CartPoleEnergyControl`: the cart-pole form of the same law. With the pole energy
  ``E = J theta_dot^2 / 2 + m g l (1 - cos theta)`` (``theta = 0`` down, ``J = I + m l^2``),
  ``dE/dt = -m l cos(theta) theta_dot x_ddot``; the cart is pushed with
  ``sat(k (E* - E) sign(-theta_dot cos theta))`` plus a weak PD term that keeps it on the track.
  With this cart's 0.4 N the pole's reaction on the cart dominates once the pole whirls, so the
  law does not reach the upright from every start: a known limit of pole-energy pumping when
  the cart force is small (the law assumes the cart acceleration is the input).
- :class:`PendubotEnergyControl`: the energy-based controller of Fantoni, Lozano and Spong
  (2000, "Energy based control of the Pendubot", IEEE TAC 45(4)). With the total energy ``E``,
  its upright value ``E_top`` and ``q1~ = q1 - pi/2``, the torque that makes
  ``V = k_E (E - E_top)^2 / 2 + k_D q1_dot^2 / 2 + k_P q1~^2 / 2`` decrease as
  ``dV/dt = -k_V q1_dot^2`` is
  ``tau = -(k_V q1_dot + k_P q1~ + k_D F1 / det) / (k_E (E - E_top) + k_D d2 / det)``, where
  ``q1_ddot = (d2 tau + F1) / det`` is the first row of ``M^{-1}([tau, 0] - C q_dot - G)``.
  It brings the arm to the homoclinic orbit of the upright equilibrium, where the LQR catches it.
- :class:`QuadrotorHoverControl`: a cascaded PD hover controller (position PD -> desired thrust
  vector -> attitude PD -> thrust difference), the classical "PD hover" of planar quadrotors.

:class:`CatchSwitch` composes a swing-up law with the LQR of
:mod:`sdec_trl.baselines.lqr`: inside the ellipsoid ``(x ⊖ x*)^T P (x ⊖ x*) < level`` (a level
set of the LQR cost-to-go, an estimate of its region of attraction) the LQR acts, elsewhere the
swing-up law.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from sdec_trl.checks import check_positive
from sdec_trl.systems import ControlSystem
from sdec_trl.systems import cartpole as _cartpole
from sdec_trl.systems import pendubot as _pendubot
from sdec_trl.systems import pendulum as _pendulum
from sdec_trl.systems import quadrotor2d as _quad
from sdec_trl.systems._math import wrap_angle

__all__ = [
    "CartPoleEnergyControl",
    "CatchSwitch",
    "PendubotEnergyControl",
    "PendulumEnergyControl",
    "QuadrotorHoverControl",
]

Tensor = torch.Tensor


def _sign(x: Tensor) -> Tensor:
    """``sign(x)`` with ``sign(0) = 1`` (a kick out of a resting state)."""
    return torch.where(x >= 0, torch.ones_like(x), -torch.ones_like(x))


class PendulumEnergyControl(nn.Module):
    """Astrom-Furuta energy pumping for the torque-driven pendulum (``pendulum``).

    Args:
        gain (float, optional): ``k`` of ``u = sat(k (E* - E) sign(theta_dot))``. Defaults to 10.

    Examples:
        >>> import torch
        >>> from sdec_trl.baselines.energy import PendulumEnergyControl
        >>> law = PendulumEnergyControl()
        >>> law(torch.tensor([[3.0, 0.5], [3.0, -0.5]]))  # at the bottom: push with the motion
        tensor([[ 2.],
                [-2.]])
    """

    def __init__(self, gain: float = 10.0) -> None:
        super().__init__()
        self.gain = check_positive("gain", gain)

    def forward(self, state: Tensor) -> Tensor:
        theta, theta_dot = state[..., 0], state[..., 1]
        energy = 0.5 * theta_dot**2 + _pendulum.G_OVER_L * torch.cos(theta)
        target = _pendulum.G_OVER_L
        u = self.gain * (target - energy) * _sign(theta_dot)
        return torch.clamp(u, -_pendulum.MAX_TORQUE, _pendulum.MAX_TORQUE)[..., None]


class CartPoleEnergyControl(nn.Module):
    """Astrom-Furuta energy pumping for the cart-pole (``cartpole``), with cart centring.

    ``a = clip(k (E* - E) sign(-theta_dot cos theta), +-pump_limit) - k_x x - k_v x_dot``,
    clipped to ``[-1, 1]`` (the action is the cart force over its 0.4 N scale): the pumping term
    is kept below the full force so that the centring terms keep the cart on its track.

    Args:
        gain (float, optional): ``k`` of the energy term (per joule). Defaults to 50.
        pump_limit (float, optional): bound on the pumping term, in ``(0, 1]``. Defaults to 0.85.
        position_gain (float, optional): ``k_x``, cart position feedback (per metre).
            Defaults to 0.3.
        velocity_gain (float, optional): ``k_v``, cart velocity feedback (per m/s).
            Defaults to 0.3.

    Examples:
        >>> import torch
        >>> from sdec_trl.baselines.energy import CartPoleEnergyControl
        >>> law = CartPoleEnergyControl()
        >>> law(torch.tensor([[0.0, 0.0, 0.1, 1.0]]))  # near the bottom: pump at the limit
        tensor([[-0.8500]])
    """

    def __init__(
        self,
        gain: float = 50.0,
        pump_limit: float = 0.85,
        position_gain: float = 0.3,
        velocity_gain: float = 0.3,
    ) -> None:
        super().__init__()
        self.gain = check_positive("gain", gain)
        self.pump_limit = check_positive("pump_limit", pump_limit)
        if self.pump_limit > 1.0:
            raise ValueError(f"pump_limit must lie in (0, 1], got {pump_limit!r}.")
        self.position_gain = check_positive("position_gain", position_gain)
        self.velocity_gain = check_positive("velocity_gain", velocity_gain)

    def forward(self, state: Tensor) -> Tensor:
        pos, vel, theta, theta_dot = state.unbind(-1)
        m, length = _cartpole.POLE_MASS, _cartpole.LENGTH
        inertia = _cartpole.INERTIA + m * length**2
        mgl = m * _cartpole.GRAVITY * length
        energy = 0.5 * inertia * theta_dot**2 + mgl * (1.0 - torch.cos(theta))
        pump = self.gain * (2.0 * mgl - energy) * _sign(-theta_dot * torch.cos(theta))
        pump = torch.clamp(pump, -self.pump_limit, self.pump_limit)
        action = pump - self.position_gain * pos - self.velocity_gain * vel
        return torch.clamp(action, -1.0, 1.0)[..., None]


class PendubotEnergyControl(nn.Module):
    """The energy-based controller of Fantoni, Lozano and Spong (2000) for the ``pendubot``.

    Args:
        k_energy, k_velocity, k_position, k_inertia (float, optional): the gains ``k_E``,
            ``k_V``, ``k_P``, ``k_D`` of the Lyapunov function (defaults 1, 0.2, 0.2, 0.05,
            tuned on the noiseless and noisy evaluation). ``k_D / k_E`` must exceed
            ``2 (d4 + d5) g d1`` (about 0.025) so that the denominator
            ``k_E (E - E_top) + k_D d2 / det`` stays positive (``E - E_top >= -2 (d4 + d5) g``,
            ``d2 / det >= 1 / d1``).

    Examples:
        >>> import math, torch
        >>> from sdec_trl.baselines.energy import PendubotEnergyControl
        >>> law = PendubotEnergyControl()
        >>> top = torch.tensor([[math.pi / 2, 0.0, 0.0, 0.0]], dtype=torch.float64)
        >>> law(top).abs().item() < 1e-6  # at the top, at rest: no torque
        True
    """

    def __init__(
        self,
        k_energy: float = 1.0,
        k_velocity: float = 0.2,
        k_position: float = 0.2,
        k_inertia: float = 0.05,
    ) -> None:
        super().__init__()
        self.k_energy = check_positive("k_energy", k_energy)
        self.k_velocity = check_positive("k_velocity", k_velocity)
        self.k_position = check_positive("k_position", k_position)
        self.k_inertia = check_positive("k_inertia", k_inertia)
        d = _pendubot
        bound = 2.0 * (d.D4 + d.D5) * d.GRAVITY * d.D1
        if self.k_inertia / self.k_energy <= bound:
            raise ValueError(
                f"k_inertia / k_energy must exceed {bound:.4f} (Fantoni et al.'s condition that "
                f"the control law's denominator stays positive), got {self.k_inertia / self.k_energy!r}."
            )

    def forward(self, state: Tensor) -> Tensor:
        d = _pendubot
        th1, th2, dth1, dth2 = state.unbind(-1)
        c2, s2 = torch.cos(th2), torch.sin(th2)
        m12 = d.D2 + d.D3 * c2
        det = d.D1 * d.D2 - (d.D3 * c2) ** 2
        h1 = -d.D3 * s2 * dth2 * dth1 - d.D3 * s2 * (dth1 + dth2) * dth2
        h2 = d.D3 * s2 * dth1 * dth1
        g1 = d.D4 * d.GRAVITY * torch.cos(th1) + d.D5 * d.GRAVITY * torch.cos(th1 + th2)
        g2 = d.D5 * d.GRAVITY * torch.cos(th1 + th2)
        f1 = -d.D2 * (h1 + g1) + m12 * (h2 + g2)  # q1_ddot = (d2 tau + f1) / det
        energy_error = d.mechanical_energy(state) - (d.D4 + d.D5) * d.GRAVITY
        q1_error = wrap_angle(th1 - math.pi / 2)
        numerator = -(
            self.k_velocity * dth1 + self.k_position * q1_error + self.k_inertia * f1 / det
        )
        denominator = self.k_energy * energy_error + self.k_inertia * d.D2 / det
        tau = numerator / denominator
        return torch.clamp(tau / d.TORQUE_SCALE, -1.0, 1.0)[..., None]


class QuadrotorHoverControl(nn.Module):
    """Cascaded PD hover controller for the planar quadrotor (``quadrotor2d``).

    Position PD gives a desired acceleration ``a = -K_p (p - p*) - K_d p_dot``; the thrust
    vector ``m (a + g e_z)`` gives the total thrust and the desired tilt
    ``theta_d = atan2(a_x, g + a_z)`` (clipped to ``max_tilt``); an attitude PD gives the
    angular acceleration, hence the thrust difference ``T2 - T1 = 2 I_yy theta_ddot / arm``.

    Args:
        position_frequency (float, optional): natural frequency of the position loops (rad/s),
            critically damped. Defaults to 5 (the rotors hover at 90% of their maximal thrust:
            stiffer loops saturate them).
        attitude_frequency (float, optional): natural frequency of the attitude loop (rad/s).
            Defaults to 30.
        max_tilt (float, optional): bound on the desired tilt (rad). Defaults to 0.3.

    Examples:
        >>> import torch
        >>> from sdec_trl.baselines.energy import QuadrotorHoverControl
        >>> hover = torch.tensor([[0.0, 0.0, 0.5, 0.0, 0.0, 0.0]])
        >>> QuadrotorHoverControl()(hover)  # half the weight on each rotor
        tensor([[0.8000, 0.8000]])
    """

    def __init__(
        self,
        position_frequency: float = 5.0,
        attitude_frequency: float = 30.0,
        max_tilt: float = 0.3,
    ) -> None:
        super().__init__()
        self.position_frequency = check_positive("position_frequency", position_frequency)
        self.attitude_frequency = check_positive("attitude_frequency", attitude_frequency)
        self.max_tilt = check_positive("max_tilt", max_tilt)

    def forward(self, state: Tensor) -> Tensor:
        q = _quad
        px, vx, pz, vz, theta, omega = state.unbind(-1)
        wp, wa = self.position_frequency, self.attitude_frequency
        ax = -(wp**2) * px - 2.0 * wp * vx
        az = -(wp**2) * (pz - q.HOVER_HEIGHT) - 2.0 * wp * vz
        up = torch.clamp(q.GRAVITY + az, min=0.1 * q.GRAVITY)
        tilt = torch.clamp(torch.atan2(ax, up), -self.max_tilt, self.max_tilt)
        total = q.MASS * up / torch.cos(tilt)
        alpha = -(wa**2) * wrap_angle(theta - tilt) - 2.0 * wa * omega
        diff = 2.0 * q.IYY * alpha / q.ARM
        thrust = torch.stack([0.5 * (total - diff), 0.5 * (total + diff)], -1)
        action = (thrust - q.THRUST_SCALE) / q.THRUST_SCALE
        return torch.clamp(action, -1.0, 1.0)


class CatchSwitch(nn.Module):
    """The LQR inside a level set of its cost-to-go, another law elsewhere.

    ``u = lqr(x)`` where ``(x ⊖ x*)^T P (x ⊖ x*) < level``, ``u = swing_up(x)`` elsewhere.

    Args:
        system (ControlSystem): gives the state error and the target.
        swing_up (nn.Module): the law away from the target, ``state -> action``.
        lqr (nn.Module): the LQR feedback, ``state -> action``.
        value_matrix (Tensor): ``P`` of the LQR cost-to-go ``[n, n]``.
        level (float): the catch level (> 0).
    """

    def __init__(
        self,
        system: ControlSystem,
        swing_up: nn.Module,
        lqr: nn.Module,
        value_matrix: Tensor,
        level: float,
    ) -> None:
        super().__init__()
        self.system = system
        self.swing_up = swing_up
        self.lqr = lqr
        self.level = check_positive("catch_level", level)
        self.register_buffer("value_matrix", value_matrix.detach().to(torch.float64).clone())
        self.register_buffer("target_state", system.target_state.to(torch.float64).clone())

    def caught(self, state: Tensor) -> Tensor:
        """Whether each state lies in the catch region (bool, ``[*B]``)."""
        e = self.system.state_error(state.to(self.value_matrix), self.target_state)
        return (e @ self.value_matrix * e).sum(-1) < self.level

    def forward(self, state: Tensor) -> Tensor:
        inside = self.caught(state)[..., None]
        swing = self.swing_up(state).to(state.dtype)
        return torch.where(inside, self.lqr(state), swing)
