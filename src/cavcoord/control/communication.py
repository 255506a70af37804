"""Imperfect communication between the coordinator and the CAVs (issue 14, item 2).

The study assumes that the coordinator measures every vehicle exactly and that the CAVs hear
it at once (its Assumption 1, study.md 4.1), and says the assumption "can be relaxed as long as
the noise in the measurements and/or delays is bounded". `Channel` relaxes it for what the
CAVs learn of the HDVs, and for the coordinator's answers to them (the scenario's
``communication`` section):

- every step the coordinator measures the HDVs in the network; the measurement carries
  Gaussian noise on position and speed, cut off at ``noise_bound_sigmas`` deviations;
- the message arrives ``delay_s`` plus a uniform random ``[0, delay_jitter_s]`` later (rounded
  up to whole steps), or is lost with probability ``loss`` (a lost message reaches no CAV; after
  ``max_losses_in_a_row`` lost ones the next arrives);
- the CAVs use the newest measurement that has arrived; an HDV of which none has arrived yet
  is reported at the start of its route, standing (it is far from every zone then).

With ``coordinator_messages`` (the default) the coordinator's answers to the CAVs, their
plans, go through the same channel. The declared delay is that of one exchange: a CAV's
request (on entering a control zone, to regain coordination) and its answer together take up
to the delay plus the jitter (a model choice: a channel with a delay per direction declares
their sum); an exchange is lost with probability ``loss`` and the CAV then asks again at the
next step (at most ``max_losses_in_a_row`` in a row), so it hears its plan at most
`Channel.staleness_s` after it asked. Every plan is made for that bound
(`cavcoord.control.coordinator.ZoneCoordinator.answer_s`): it begins with what the CAV does
until then, which the coordinator knows (it holds its speed, flies the trajectory it is
committed to, or brakes at u_min where those would close in on the planned vehicle ahead),
and is solved from where that leaves it. So a plan is never heard after it began, and the
plans of the CAVs behind rely on what the CAV really does; within the bound the actual delay
changes nothing the CAV does, so it is not drawn. A plan that must change at once (a conflict
with the trajectory announced ahead) cannot be heard in time: that CAV switches to W99
instead. Noise does not reach the answers (a CAV knows its own state).

What stays exact: each CAV's own state, and the gap to and speed of the vehicle physically
ahead (on-board sensing, SUMO's leader); what a CAV upstream of a zone reads of its queue (the
reservations, the metering of `meter_next_zone`). The HDV rows of events.parquet are what the
coordinator measured.

The bounds give the largest error of a reported HDV state: its age is at most
``staleness_s`` = delay + jitter (in whole steps) + max losses steps, its position error at
most the noise bound plus what it can drive, faster or slower, in that time. `Margins` widens
the CAVs' yield checks by exactly that (`cavcoord.control.layer`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Margins:
    """How far a reported HDV state may be from the true one: the age of the report [s], the
    position and speed errors of the measurement [m, m/s], and the HDVs' largest acceleration
    and braking [m/s^2]."""

    staleness_s: float
    position_m: float
    speed_mps: float
    accel_mps2: float
    decel_mps2: float

    def ahead_m(self, speed: float) -> float:
        """How much further along the true position may be than the reported one [m]."""
        s = self.staleness_s
        return self.position_m + (speed + self.speed_mps) * s + 0.5 * self.accel_mps2 * s * s

    def fastest_mps(self, speed: float) -> float:
        """The fastest the HDV may be now [m/s]."""
        return speed + self.speed_mps + self.accel_mps2 * self.staleness_s

    def slowest_mps(self, speed: float) -> float:
        """The slowest the HDV may be now [m/s]."""
        return max(0.0, speed - self.speed_mps - self.decel_mps2 * self.staleness_s)


class Channel:
    """The HDV states the CAVs hear, step by step (module docstring)."""

    def __init__(self, spec, is_hdv: np.ndarray, step_s: float, seed: int) -> None:
        self.spec = spec
        self.step_s = step_s
        self.is_hdv = is_hdv
        count = len(is_hdv)
        self._rng = np.random.default_rng([int(seed), 14])  # its own stream, by the run seed
        self._position = np.zeros(count)  # the newest measurement that arrived, per vehicle
        self._speed = np.zeros(count)
        self._measured_at = np.full(count, -math.inf)
        self._pending: list[tuple[int, float, np.ndarray, np.ndarray, np.ndarray]] = []
        self._lost_in_a_row = 0
        self._step = 0

    @property
    def staleness_s(self) -> float:
        """The oldest a report can be [s]: the longest delay (in whole steps), plus one step
        for each message that may be lost in a row (none without losses)."""
        spec = self.spec
        steps = math.ceil((spec.delay_s + spec.delay_jitter_s) / self.step_s - 1e-9)
        lost = spec.max_losses_in_a_row if spec.loss > 0.0 else 0
        return (steps + lost) * self.step_s

    def margins(self, accel_mps2: float, decel_mps2: float) -> Margins:
        spec = self.spec
        return Margins(
            self.staleness_s,
            spec.noise_bound_sigmas * spec.position_noise_m,
            spec.noise_bound_sigmas * spec.speed_noise_mps,
            accel_mps2,
            decel_mps2,
        )

    def _noise(self, sigma: float, n: int) -> np.ndarray:
        if sigma <= 0.0:
            return np.zeros(n)
        bound = self.spec.noise_bound_sigmas
        return sigma * np.clip(self._rng.standard_normal(n), -bound, bound)

    def view(
        self, now: float, index: np.ndarray, positions: np.ndarray, speeds: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """This step's positions and speeds as the CAVs know them: the HDVs' replaced by the
        newest measurement that has arrived (the others' unchanged)."""
        spec = self.spec
        self._step += 1
        hdv = np.flatnonzero(self.is_hdv[index])
        k = index[hdv]
        lost = False
        if spec.loss > 0.0:
            lost = self._rng.random() < spec.loss and self._lost_in_a_row < spec.max_losses_in_a_row
            self._lost_in_a_row = self._lost_in_a_row + 1 if lost else 0
        if not lost and len(k):
            delay = spec.delay_s
            if spec.delay_jitter_s > 0.0:
                delay += spec.delay_jitter_s * self._rng.random()
            arrives = self._step + math.ceil(delay / self.step_s - 1e-9)
            noisy_p = positions[hdv] + self._noise(spec.position_noise_m, len(k))
            noisy_v = np.maximum(0.0, speeds[hdv] + self._noise(spec.speed_noise_mps, len(k)))
            self._pending.append((arrives, now, k, noisy_p, noisy_v))
        if self._pending:
            due = [m for m in self._pending if m[0] <= self._step]
            if due:
                self._pending = [m for m in self._pending if m[0] > self._step]
                for _, measured_at, kk, p, v in sorted(due, key=lambda m: m[1]):
                    newer = self._measured_at[kk] < measured_at
                    self._position[kk[newer]] = p[newer]
                    self._speed[kk[newer]] = v[newer]
                    self._measured_at[kk[newer]] = measured_at
        positions = positions.copy()
        speeds = speeds.copy()
        positions[hdv] = self._position[k]  # (0 and standing until the first one arrives)
        speeds[hdv] = self._speed[k]
        return positions, speeds
