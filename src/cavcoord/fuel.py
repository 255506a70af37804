"""Fuel: the Kamal et al. (2013) polynomial rate, integrated exactly over every simulation step.

The rate is f(v, u) = b0 + b1 v + b2 v^2 + b3 v^3 + u (c0 + c1 v + c2 v^2) [mL/s] (models.md 3),
with the acceleration term counted only for u > 0 when the model's ``gate_braking`` is on (the
default). With SUMO's ballistic update a vehicle's speed is linear within a step (constant u),
so f is a cubic in time there and Simpson's rule over the step is its exact integral.

Pure functions on arrays; `FuelMeter` batches the per-step work so the simulation loop only
copies three small arrays each step (see `FuelMeter` for the one step per stop where the
speed is not linear).
"""

from __future__ import annotations

import numpy as np

from cavcoord.scenario import Fuel

ML_PER_US_GALLON = 3785.41
M_PER_MILE = 1609.344


def cruise_rate(speed_mps, model: Fuel) -> np.ndarray:
    """The speed terms of the rate, b0 + b1 v + b2 v^2 + b3 v^3 ("cruise") [mL/s]."""
    v = np.asarray(speed_mps, dtype=float)
    return model.b0_ml_per_s + v * (
        model.b1_ml_per_m + v * (model.b2_ml_s_per_m2 + v * model.b3_ml_s2_per_m3)
    )


def traction_rate(speed_mps, accel_mps2, model: Fuel) -> np.ndarray:
    """The acceleration term, u (c0 + c1 v + c2 v^2) ("traction"; u > 0 only with the braking
    gate) [mL/s]."""
    v = np.asarray(speed_mps, dtype=float)
    u = np.asarray(accel_mps2, dtype=float)
    traction = np.maximum(u, 0.0) if model.gate_braking else u
    return traction * (
        model.c0_ml_s_per_m + v * (model.c1_ml_s2_per_m2 + v * model.c2_ml_s3_per_m3)
    )


def fuel_rate(speed_mps, accel_mps2, model: Fuel) -> np.ndarray:
    """Instantaneous fuel rate f(v, u) = cruise + traction [mL/s]."""
    return cruise_rate(speed_mps, model) + traction_rate(speed_mps, accel_mps2, model)


def step_fuel_parts_ml(
    start_speed_mps, end_speed_mps, step_s: float, model: Fuel
) -> tuple[np.ndarray, np.ndarray]:
    """Cruise and traction fuel over one step whose speed changes linearly [mL] (each exact:
    a cubic in time, so Simpson's rule integrates it)."""
    v0 = np.asarray(start_speed_mps, dtype=float)
    v1 = np.asarray(end_speed_mps, dtype=float)
    u = (v1 - v0) / step_s
    middle = 0.5 * (v0 + v1)
    weight = step_s / 6.0
    cruise = weight * (
        cruise_rate(v0, model) + 4.0 * cruise_rate(middle, model) + cruise_rate(v1, model)
    )
    traction = weight * (
        traction_rate(v0, u, model)
        + 4.0 * traction_rate(middle, u, model)
        + traction_rate(v1, u, model)
    )
    return cruise, traction


def step_fuel_ml(start_speed_mps, end_speed_mps, step_s: float, model: Fuel) -> np.ndarray:
    """Fuel over one step whose speed changes linearly from start to end [mL] (exact)."""
    cruise, traction = step_fuel_parts_ml(start_speed_mps, end_speed_mps, step_s, model)
    return cruise + traction


def fuel_economy_km_per_l(distance_m, fuel_ml) -> np.ndarray:
    """Distance per fuel [km/L] (metres per millilitre); NaN where no fuel was used."""
    distance = np.asarray(distance_m, dtype=float)
    fuel = np.asarray(fuel_ml, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(fuel > 0, distance / fuel, np.nan)


def km_per_l_to_mpg(km_per_l) -> np.ndarray:
    """Convert km/L to US miles per gallon."""
    return np.asarray(km_per_l, dtype=float) * ML_PER_US_GALLON / M_PER_MILE


SEGMENT_M = 50.0  # the corridor segments fuel is reported over [m]


class RoutePieces:
    """Each route cut into pieces at every multiple of `SEGMENT_M` and at every zone boundary,
    so that the fuel of a piece belongs to one 50 m segment and to one part of one zone.

    ``boundaries`` maps a route code (the vehicles' ``route_codes``) to its sorted cut points
    [m], from 0 to the route's length (`cavcoord.simulation.route_pieces` labels the pieces)."""

    def __init__(
        self,
        route_codes: np.ndarray,
        boundaries: dict[int, np.ndarray],
    ) -> None:
        self.route_codes = np.asarray(route_codes, dtype=np.int64)
        self.boundaries = {r: np.asarray(b, dtype=float) for r, b in boundaries.items()}
        self.count = max((len(b) - 1 for b in self.boundaries.values()), default=1)

    def locate(self, index: np.ndarray, position_m: np.ndarray) -> np.ndarray:
        """The piece (within its route) of each vehicle ``index`` at ``position_m``; a position
        before the route's start or past its end (by the round-off of a step's midpoint) counts
        in the first or last piece, so that the pieces keep adding up to the total."""
        codes = self.route_codes[index]
        piece = np.zeros(len(index), dtype=np.int64)
        for code, cuts in self.boundaries.items():
            rows = codes == code
            if rows.any():
                found = np.searchsorted(cuts, position_m[rows], side="right") - 1
                piece[rows] = np.clip(found, 0, len(cuts) - 2)
        return piece


class FuelMeter:
    """Per-vehicle fuel totals, integrated step by step in batches.

    Each step the loop hands over the vehicles' indices (rows of the demand table) and their
    speeds at the start and end of the step; whenever ``batch_rows`` rows have gathered, and
    at the end, the batch is integrated at once.

    Exactness assumes the speed is linear over each step, as SUMO's ballistic update makes
    it, except in a step where a vehicle comes to a stop part-way: SUMO then stops it
    within the step, and the linear model spreads that over the whole step (a small error
    at stops, on the order of the idle rate times a fraction of a step).
    """

    def __init__(
        self,
        vehicles: int,
        step_s: float,
        model: Fuel,
        batch_rows: int = 1 << 16,
        pieces: RoutePieces | None = None,
    ):
        self.cruise_ml = np.zeros(vehicles)
        self.traction_ml = np.zeros(vehicles)
        self._step_s = step_s
        self._model = model
        self._pieces = pieces
        # per vehicle and piece of its route (`RoutePieces`): cruise and traction fuel [mL]
        width = pieces.count if pieces is not None else 0
        self.piece_cruise_ml = np.zeros((vehicles, width))
        self.piece_traction_ml = np.zeros((vehicles, width))
        self._grow(batch_rows)
        self._used = 0

    @property
    def total_ml(self) -> np.ndarray:
        """Per-vehicle totals of what has been integrated [mL]."""
        return self.cruise_ml + self.traction_ml

    def add(
        self,
        index: np.ndarray,
        start_speed: np.ndarray,
        end_speed: np.ndarray,
        position_m: np.ndarray | None = None,
    ) -> None:
        """Add one step of the vehicles ``index`` (speeds at the step's start and end [m/s],
        positions along their routes at its end [m], needed with pieces)."""
        n = len(index)
        if self._used + n > len(self._index):
            self.flush()
            if n > len(self._index):
                self._grow(n)
        end = self._used + n
        self._index[self._used : end] = index
        self._v0[self._used : end] = start_speed
        self._v1[self._used : end] = end_speed
        if self._pieces is not None:
            self._p[self._used : end] = position_m
        self._used = end

    def flush(self) -> np.ndarray:
        """Integrate what is batched; return the per-vehicle totals [mL]."""
        if self._used:
            used = self._used
            index = self._index[:used]
            v0, v1 = self._v0[:used], self._v1[:used]
            cruise, traction = step_fuel_parts_ml(v0, v1, self._step_s, self._model)
            count = len(self.cruise_ml)
            self.cruise_ml += np.bincount(index, weights=cruise, minlength=count)
            self.traction_ml += np.bincount(index, weights=traction, minlength=count)
            if self._pieces is not None:
                # the position half-way through the step (the end less half its distance)
                middle = self._p[:used] - 0.25 * (v0 + v1) * self._step_s
                width = self._pieces.count
                flat = index * width + self._pieces.locate(index, middle)
                size = count * width
                self.piece_cruise_ml += np.bincount(flat, cruise, size).reshape(count, width)
                self.piece_traction_ml += np.bincount(flat, traction, size).reshape(count, width)
            self._used = 0
        return self.total_ml

    def _grow(self, rows: int) -> None:
        self._index = np.empty(rows, dtype=np.int64)
        self._v0 = np.empty(rows)
        self._v1 = np.empty(rows)
        self._p = np.empty(rows)
