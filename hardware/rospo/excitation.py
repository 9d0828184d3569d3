"""The rig's own open-loop excitation, for turrets that can only push one way round.

A ROSPO turret pushes within ±90° of its neutral direction, and at neutral the turrets push
tangentially, all the same way round (``deploy/rig/rospo.toml``). So the rotors can speed the
platform's rotation up but never slow it down: only friction does that, and the emulated
platform has none. The simulated rig's excitation (ω oscillating about ω0, a world-fixed
Lissajous force, :class:`~hardware.sim.excitation.ExcitationProfile`) does not suit them: braking
requests are clamped into extra spin, and a force fixed in the world turns in the body frame, so
every turret's servo swings end to end twice a revolution, pushing tangentially on the way —
ω ran away (8.5 rad/s after 60 s on the emulated rig, 260 rad/s with a braking-free split).

:class:`PushingExcitation` asks only for what the turrets can do:

* **spin**: ω_d never decreases; it spins up to ``omega0``, then rises in smooth pulses
  ω̇_d = A (1 - cos 2πs/P) / 2, each followed by a coast, until ``omega_max`` (stage 9 sees J in
  the pulses), tracked by ``τ = J (ω̇_d + k_ω (ω_d - ω))`` with the push shared by all turrets;
* **push**: every turret pushes sideways at the end of its servo range, away from the CoM, with a
  slowly varying strength. That force is fixed in the body and turns with it, so the CoM runs
  round small circles (radius ‖F‖ / (m ω²), a few cm): velocity and force that vary in the world
  (stage 11) and, with the strengths varying, in the body (stage 9's z_C) — and no servo ever
  crosses its range;
* weak feedback on the CoM velocity and position keeps the platform where it started.

:func:`allocate_pushing_forces` splits the wanted net force and moment over the turrets: the
preferred sideways pushes plus the minimum-norm correction, with the tangential part ≥ 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from hardware.sim.excitation import smoothstep
from hardware.sim.load import Vec2


@dataclass(frozen=True)
class PushingExcitation:
    """The desired motion and the turrets' preferred pushes.

    Spin: ``omega0``, ``omega_max`` rad/s (the sign of ``omega0`` is the sense the turrets
    drive), ``spinup_s``; pulses of peak ``pulse_accel`` rad/s² lasting ``pulse_s`` and adding
    ``pulse_accel · pulse_s / 2`` rad/s each, ``coast_s`` apart; ``k_omega`` 1/s.
    Push: strength ``push_n`` ± ``push_swing_n`` N, turret i swinging with period
    ``push_periods_s[i % len]`` s, faded in over ``push_fade_s`` once the spin-up is done (a push
    on a slowly turning platform would carry it far). Station keeping: ``k_v`` 1/s, ``k_p`` 1/s².
    The defaults reach 1.6 rad/s at 3 + 4 × 12 - 6 = 45 s. Why not faster: stage 10's
    v_C = v_i + ω Q (ẑ_C - ẑ_i) turns every mm of position error into ω mm/s, and at 2.2 rad/s
    (pulses of 0.1 rad/s²) one live 60 s run in five on 2 cores ended with v_C 7 cm/s off;
    at 1.6 rad/s the worst of five was under 3 cm/s. J stays well identified with 0.05 rad/s²."""

    omega0: float = 1.0
    omega_max: float = 1.6
    spinup_s: float = 3.0
    pulse_accel: float = 0.05
    pulse_s: float = 6.0
    coast_s: float = 6.0
    k_omega: float = 2.0
    push_n: float = 0.6
    push_swing_n: float = 0.3
    push_periods_s: tuple[float, ...] = (7.0, 9.0, 11.0, 13.0)
    push_fade_s: float = 3.0
    k_v: float = 0.3
    k_p: float = 0.1

    @property
    def pulses(self) -> int:
        """How many pulses take ω_d from omega0 to omega_max."""
        step = self.pulse_accel * self.pulse_s / 2.0
        rise = abs(self.omega_max) - abs(self.omega0)
        return max(0, math.ceil(rise / step - 1e-9)) if step > 0 else 0

    def rate(self, t: float) -> tuple[float, float]:
        """(ω_d rad/s, ω̇_d rad/s²) at time t (s since the excitation started); ω̇_d has the
        sign of omega0 or is zero."""
        env, denv = smoothstep(t / self.spinup_s)
        sign = math.copysign(1.0, self.omega0)
        w, dw = self.omega0 * env, self.omega0 * denv / self.spinup_s
        s = t - self.spinup_s
        if s <= 0.0:
            return w, dw
        A, P = self.pulse_accel, self.pulse_s
        cycle = P + self.coast_s
        k, within = divmod(s, cycle)
        done = min(int(k) + (within >= P), self.pulses)  # a pulse is done once its coast starts
        w += sign * done * A * P / 2.0
        if done >= self.pulses or within >= P:
            return w, dw
        phase = 2.0 * math.pi * within / P
        return (w + sign * A / 2.0 * (within - P / (2.0 * math.pi) * math.sin(phase)),
                dw + sign * A / 2.0 * (1.0 - math.cos(phase)))

    def push(self, t: float, n: int) -> list[float]:
        """Preferred sideways push of each of ``n`` turrets (N, ≥ 0) at time t."""
        fade, _ = smoothstep((t - self.spinup_s) / self.push_fade_s)
        periods = self.push_periods_s
        return [fade * (self.push_n + self.push_swing_n * math.sin(
                    2.0 * math.pi * t / periods[i % len(periods)] + i))
                for i in range(n)]


def pushing_sense(arms: Sequence[Vec2], neutral: Sequence[Vec2]) -> float:
    """+1 if the turrets at neutral (unit directions ``neutral``, at ``arms`` m from the CoM)
    turn the platform counter-clockwise, -1 if clockwise: the only sense they can drive."""
    moment = sum(r[0] * u[1] - r[1] * u[0] for r, u in zip(arms, neutral, strict=True))
    return 1.0 if moment >= 0.0 else -1.0


def sideways(arms: Sequence[Vec2], neutral: Sequence[Vec2]) -> list[Vec2]:
    """Each turret's unit direction at the end of its ±90° servo range that points away from
    the CoM (m, world ``arms``): neutral turned by +90° or -90°."""
    out = []
    for r, u in zip(arms, neutral, strict=True):
        d = (-u[1], u[0])
        out.append(d if r[0] * d[0] + r[1] * d[1] >= 0.0 else (-d[0], -d[1]))
    return out


def allocate_pushing_forces(F: Vec2, tau: float, arms: Sequence[Vec2], neutral: Sequence[Vec2],
                            preferred: Sequence[float] | None = None) -> list[Vec2]:
    """Contact forces (N, world) with net force ``F`` (N) and net moment ``tau`` (N·m, about
    the CoM), for turrets at ``arms`` (m, world, from the CoM) whose servo range is ±90° about
    the unit neutral direction u_i (``neutral``, world).

    f_i = a_i e_i + β s u_i, with e_i = :func:`sideways`, s = :func:`pushing_sense` and a push
    β ≥ 0 shared by all: the (a, β) nearest (a⁰, 0) that meets (F, τ), a⁰ = ``preferred``
    (N, default zero). When that needs β < 0 (less spin than the sideways forces give), β = 0
    and the a_i nearest a⁰ meet F alone; the moment is then the sideways forces' own,
    (O - CoM) × F for turrets whose neutral is tangential about a centre O. Rotor limits are left to
    :func:`hardware.forces.turret_command`."""
    e = sideways(arms, neutral)
    a0 = list(preferred) if preferred is not None else [0.0] * len(e)
    sense = pushing_sense(arms, neutral)
    columns = [(d[0], d[1], r[0] * d[1] - r[1] * d[0]) for d, r in zip(e, arms, strict=True)]
    push = (sense * sum(u[0] for u in neutral), sense * sum(u[1] for u in neutral),
            sense * sum(r[0] * u[1] - r[1] * u[0] for r, u in zip(arms, neutral, strict=True)))
    have = [sum(a * c[k] for a, c in zip(a0, columns, strict=True)) for k in range(3)]
    y = _solve3(_gram([*columns, push]), (F[0] - have[0], F[1] - have[1], tau - have[2]))
    beta = _dot3(push, y)
    if beta < 0.0:
        # the optimum with β ≥ 0 has β = 0. The sideways forces are radial about the turrets'
        # centre O, so their moment about the CoM is (O - CoM) × (their net force): fixed by F,
        # and only F can be met
        beta = 0.0
        g = _gram(columns)
        y = _solve3([[g[0][0], g[0][1], 0.0], [g[1][0], g[1][1], 0.0], [0.0, 0.0, 1.0]],
                    (F[0] - have[0], F[1] - have[1], 0.0))
    forces = []
    for a_pref, c, d, u in zip(a0, columns, e, neutral, strict=True):
        a = a_pref + _dot3(c, y)
        forces.append((a * d[0] + beta * sense * u[0], a * d[1] + beta * sense * u[1]))
    return forces


def _gram(columns: Sequence[tuple[float, float, float]]) -> list[list[float]]:
    return [[sum(c[i] * c[j] for c in columns) for j in range(3)] for i in range(3)]


def _dot3(a: Sequence[float], b: Sequence[float]) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _solve3(M: list[list[float]], b: Sequence[float]) -> list[float]:
    """M y = b by Cramer's rule, M symmetric positive semi-definite; a tiny ridge keeps a
    rank-deficient M (the moment row of sideways forces through the CoM) solvable."""
    ridge = 1e-9 * (M[0][0] + M[1][1] + M[2][2] + 1e-12)
    m = [[M[i][j] + (ridge if i == j else 0.0) for j in range(3)] for i in range(3)]

    def det(a: list[list[float]]) -> float:
        return (a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
                - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
                + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0]))

    d = det(m)
    out = []
    for k in range(3):
        mk = [[b[i] if j == k else m[i][j] for j in range(3)] for i in range(3)]
        out.append(det(mk) / d)
    return out
