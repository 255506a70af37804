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


def fuel_rate(speed_mps, accel_mps2, model: Fuel) -> np.ndarray:
    """Instantaneous fuel rate f(v, u) [mL/s]."""
    v = np.asarray(speed_mps, dtype=float)
    u = np.asarray(accel_mps2, dtype=float)
    cruise = model.b0_ml_per_s + v * (
        model.b1_ml_per_m + v * (model.b2_ml_s_per_m2 + v * model.b3_ml_s2_per_m3)
    )
    traction = np.maximum(u, 0.0) if model.gate_braking else u
    return cruise + traction * (
        model.c0_ml_s_per_m + v * (model.c1_ml_s2_per_m2 + v * model.c2_ml_s3_per_m3)
    )


def step_fuel_ml(start_speed_mps, end_speed_mps, step_s: float, model: Fuel) -> np.ndarray:
    """Fuel over one step whose speed changes linearly from start to end [mL] (exact)."""
    v0 = np.asarray(start_speed_mps, dtype=float)
    v1 = np.asarray(end_speed_mps, dtype=float)
    u = (v1 - v0) / step_s
    middle = 0.5 * (v0 + v1)
    return (step_s / 6.0) * (
        fuel_rate(v0, u, model) + 4.0 * fuel_rate(middle, u, model) + fuel_rate(v1, u, model)
    )


def fuel_economy_km_per_l(distance_m, fuel_ml) -> np.ndarray:
    """Distance per fuel [km/L] (metres per millilitre); NaN where no fuel was used."""
    distance = np.asarray(distance_m, dtype=float)
    fuel = np.asarray(fuel_ml, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(fuel > 0, distance / fuel, np.nan)


def km_per_l_to_mpg(km_per_l) -> np.ndarray:
    """Convert km/L to US miles per gallon."""
    return np.asarray(km_per_l, dtype=float) * ML_PER_US_GALLON / M_PER_MILE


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

    def __init__(self, vehicles: int, step_s: float, model: Fuel, batch_rows: int = 1 << 16):
        self.total_ml = np.zeros(vehicles)
        self._step_s = step_s
        self._model = model
        self._index = np.empty(batch_rows, dtype=np.int64)
        self._v0 = np.empty(batch_rows)
        self._v1 = np.empty(batch_rows)
        self._used = 0

    def add(self, index: np.ndarray, start_speed: np.ndarray, end_speed: np.ndarray) -> None:
        """Add one step of the vehicles ``index`` (speeds at the step's start and end) [m/s]."""
        n = len(index)
        if self._used + n > len(self._index):
            self.flush()
            if n > len(self._index):
                self._grow(n)
        end = self._used + n
        self._index[self._used : end] = index
        self._v0[self._used : end] = start_speed
        self._v1[self._used : end] = end_speed
        self._used = end

    def flush(self) -> np.ndarray:
        """Integrate what is batched; return the per-vehicle totals [mL]."""
        if self._used:
            used = self._used
            fuel = step_fuel_ml(self._v0[:used], self._v1[:used], self._step_s, self._model)
            self.total_ml += np.bincount(
                self._index[:used], weights=fuel, minlength=len(self.total_ml)
            )
            self._used = 0
        return self.total_ml

    def _grow(self, rows: int) -> None:
        self._index = np.empty(rows, dtype=np.int64)
        self._v0 = np.empty(rows)
        self._v1 = np.empty(rows)
