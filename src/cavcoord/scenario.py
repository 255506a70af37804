"""The typed, frozen scenario model: corridor geometry, vehicles, demand and simulation settings.

A scenario is loaded from TOML (`load_scenario`), validated by pydantic and frozen. Every field
carries its unit in its name and a description; `scenario_to_toml` writes a file that loads back
to an equal scenario. The built-in scenarios live in ``cavcoord/scenarios/*.toml``.

Corridor positions are metres along the test route from its start. The three scenarios are
indexed z = 1 (on-ramp merge), 2 (speed reduction zone), 3 (roundabout); each has a control
zone of length L_z upstream of its merging zone.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from collections.abc import Sequence
from importlib import resources
from pathlib import Path
from typing import ClassVar, Literal, TypeVar, get_args

import tomli_w
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from cavcoord.errors import UserError

ModelT = TypeVar("ModelT", bound=BaseModel)


class ScenarioError(UserError, ValueError):
    """A scenario file or name that cannot be used; the message is one sentence for the user."""


class _Frozen(BaseModel):
    model_config = ConfigDict(
        extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False
    )


class OnRampMerge(_Frozen):
    """Scenario z = 1: an on-ramp joins the single-lane main road."""

    merge_position_m: float = Field(
        400.0, gt=0, description="corridor position where the ramp joins (merging zone start) [m]"
    )
    merging_zone_length_m: float = Field(
        30.0, gt=0, description="length S_1 of the merging zone downstream of the merge point [m]"
    )
    control_zone_length_m: float = Field(
        150.0, gt=0, description="length L_1 of the control zone upstream of the merge point [m]"
    )
    speed_limit_mps: float = Field(
        40.0, gt=0, description="speed limit of the main road from the start to the SRZ [m/s]"
    )
    ramp_length_m: float = Field(
        250.0, gt=0, description="length of the on-ramp up to the merge point [m]"
    )
    ramp_speed_limit_mps: float = Field(40.0, gt=0, description="speed limit on the on-ramp [m/s]")
    ramp_angle_deg: float = Field(
        12.0, gt=0, lt=90, description="angle between the ramp and the main road (drawing) [deg]"
    )
    ramp_visibility_m: float = Field(
        150.0,
        gt=0,
        description="distance before the merge from which ramp drivers see main-road traffic "
        "(SUMO connection visibility) [m]",
    )


class SpeedReductionZone(_Frozen):
    """Scenario z = 2: the speed limit drops; there is no crossing traffic."""

    start_position_m: float = Field(
        700.0, gt=0, description="corridor position where the reduced limit begins [m]"
    )
    length_m: float = Field(120.0, gt=0, description="length of the reduced-speed section [m]")
    speed_limit_mps: float = Field(
        18.6, gt=0, description="speed limit inside the speed reduction zone [m/s]"
    )
    control_zone_length_m: float = Field(
        150.0, gt=0, description="length L_2 of the control zone upstream of the zone [m]"
    )


class Roundabout(_Frozen):
    """Scenario z = 3: a single-lane roundabout; entries yield to circulating traffic.

    The test route enters from the west arm and leaves by the east arm (half a turn,
    anticlockwise). The adjacent road enters upstream of the test route's entry, circulates
    past it and leaves at a later exit, so its vehicles have priority over the test route's.
    """

    entry_position_m: float = Field(
        1000.0, gt=0, description="corridor position of the test route's yield line [m]"
    )
    radius_m: float = Field(20.0, gt=0, description="radius of the circulating lane [m]")
    merging_zone_length_m: float = Field(
        15.0, gt=0, description="length S_3 of the merging (conflict) zone after the entry [m]"
    )
    control_zone_length_m: float = Field(
        150.0, gt=0, description="length L_3 of the control zone upstream of the entry [m]"
    )
    speed_limit_mps: float = Field(
        25.0,
        gt=0,
        description="speed limit from the end of the SRZ through the roundabout to the end [m/s]",
    )
    curvature_caps_speed: bool = Field(
        False,
        description="whether the circulating and turning speeds are capped by curvature "
        "(v <= sqrt(a_lat * r)); false reproduces the study's uniform 25 m/s",
    )
    max_lateral_accel_mps2: float = Field(
        5.5, gt=0, description="lateral acceleration used by the curvature cap [m/s^2]"
    )
    exit_length_m: float = Field(
        120.0, gt=0, description="length of the test route after the roundabout's east exit [m]"
    )
    entry_visibility_m: float = Field(
        100.0,
        gt=0,
        description="distance before an entry's yield line from which drivers see circulating "
        "traffic (SUMO connection visibility; VISSIM's conflict-area default is 100 m) [m]",
    )
    adjacent_entry_arm: Literal["north", "east", "south"] = Field(
        "north", description="arm by which the adjacent road enters the roundabout"
    )
    adjacent_exit_arm: Literal["north", "east", "south", "west"] = Field(
        "south", description="arm by which the adjacent road leaves the roundabout"
    )
    adjacent_approach_length_m: float = Field(
        200.0, gt=0, description="length of the adjacent road before the roundabout [m]"
    )
    adjacent_exit_length_m: float = Field(
        100.0, gt=0, description="length of the adjacent road after the roundabout [m]"
    )

    @model_validator(mode="after")
    def _adjacent_passes_entry(self) -> Roundabout:
        # Arms in anticlockwise (driving) order from the test route's west entry. The adjacent
        # flow must pass the west entry, so it leaves after west and before its own entry arm.
        entry = ARMS.index(self.adjacent_entry_arm)
        exit_ = ARMS.index(self.adjacent_exit_arm)
        if not 0 < exit_ < entry:
            raise ValueError(
                f"an adjacent road entering at '{self.adjacent_entry_arm}' must leave at an arm "
                "it reaches after circulating past the west entry: "
                + (", ".join(f"'{a}'" for a in ARMS[1:entry]) or "none exists, enter further on")
            )
        return self


ARMS = ("west", "south", "east", "north")
"""Roundabout arms in anticlockwise driving order, starting at the test route's entry."""


class Wiedemann99(_Frozen):
    """Wiedemann 99 car-following parameters (VISSIM defaults, `models.md` 1.1)."""

    cc0_m: float = Field(1.5, ge=0, description="CC0 standstill distance (SUMO minGap) [m]")
    cc1_s: float = Field(0.9, ge=0, description="CC1 headway time [s]")
    cc2_m: float = Field(4.0, ge=0, description="CC2 following oscillation distance [m]")
    cc3_s: float = Field(-8.0, le=0, description="CC3 threshold for entering deceleration [s]")
    cc4_mps: float = Field(-0.35, le=0, description="CC4 negative speed difference threshold [m/s]")
    cc5_mps: float = Field(0.35, ge=0, description="CC5 positive speed difference threshold [m/s]")
    cc6: float = Field(
        11.44, ge=0, description="CC6 distance dependency of oscillation [10^-4 1/(m s)]"
    )
    cc7_mps2: float = Field(0.25, ge=0, description="CC7 oscillation acceleration [m/s^2]")
    cc8_mps2: float = Field(
        3.5, gt=0, description="CC8 desired acceleration from standstill [m/s^2]"
    )
    cc9_mps2: float = Field(1.5, gt=0, description="CC9 desired acceleration at 80 km/h [m/s^2]")


class IDM(_Frozen):
    """Intelligent Driver Model parameters of HDVs (SUMO's IDM; Treiber, Hennecke & Helbing 2000;
    defaults: the highway values of Treiber & Kesting, Traffic Flow Dynamics, 2013, table 11.2,
    except the acceleration and deceleration, which are every vehicle's u_max and |u_min|)."""

    tau_s: float = Field(1.0, gt=0, description="desired time gap T (SUMO tau) [s]")
    min_gap_m: float = Field(2.0, ge=0, description="standstill gap s0 (SUMO minGap) [m]")
    delta: float = Field(4.0, gt=0, description="acceleration exponent delta [-]")
    decel_mps2: float = Field(
        3.0,
        gt=0,
        description="comfortable deceleration b (SUMO decel), at most |u_min|; by default "
        "|u_min|, the braking limit of every model here (Treiber & Kesting's 1.5 m/s^2 lowers "
        "the yield lines' capacity so much that the high volume jams, docs/sensitivity.md) "
        "[m/s^2]",
    )


class EIDM(IDM):
    """Extended IDM parameters of HDVs (SUMO's EIDM, Salles, Kaufmann & Reuss 2020): the IDM
    with a reaction time, estimation errors and driving errors (SUMO's defaults)."""

    reaction_time_s: float = Field(
        0.5, ge=0, description="reaction time between action points (SUMO treaction) [s]"
    )
    sigma_leader: float = Field(
        0.02, ge=0, description="error in estimating the leader's speed (SUMO sigmaleader) [-]"
    )
    sigma_gap: float = Field(
        0.1, ge=0, description="error in estimating the gap (SUMO sigmagap) [-]"
    )
    sigma_error: float = Field(
        0.1, ge=0, description="driving (acceleration) error (SUMO sigmaerror) [-]"
    )
    jerk_max_mps3: float = Field(3.0, gt=0, description="maximum jerk (SUMO jerkmax) [m/s^3]")


class Krauss(_Frozen):
    """Krauss model parameters of HDVs (SUMO's default model, Krauss 1998; SUMO's defaults)."""

    tau_s: float = Field(1.0, gt=0, description="reaction time / desired headway (tau) [s]")
    min_gap_m: float = Field(2.5, ge=0, description="standstill gap (SUMO minGap) [m]")
    sigma: float = Field(0.5, ge=0, le=1, description="driver imperfection (dawdling) sigma [-]")


class HumanImperfection(_Frozen):
    """Imperfect human drivers (off by default): a reaction time and imperfect perception.

    - ``action_step_s``: drivers decide only every so many seconds (SUMO's actionStepLength,
      its model of reaction time, for every car-following model) and keep their
      acceleration in between, so they react late and overshoot.
    - An awareness below 1 gives every HDV SUMO's driver-state device: an Ornstein-Uhlenbeck
      error process (time scale ``error_time_scale`` x awareness, intensity
      ``error_noise_intensity`` x (1 - awareness)) perturbs the gap and the speed difference
      to the leader that SUMO's IDM and Krauss perceive; SUMO's W99 and EIDM ignore those
      errors (EIDM has its own, `EIDM`). ``free_speed_error`` perturbs the perceived own speed
      under every model, W99 too; it is 0 in the presets because measured, it slows free
      drivers far below their desired speed (to about 15 m/s on the 40 m/s road at awareness
      0.5-0.7) instead of making them oscillate around it (docs/sensitivity.md).

    CAVs are never imperfect.
    """

    action_step_s: float | None = Field(
        None,
        gt=0,
        le=2,
        description="the HDVs' reaction time: they decide every this many seconds (SUMO "
        "actionStepLength, a whole number of steps); empty: every step [s]",
    )

    awareness: float = Field(
        1.0,
        gt=0,
        le=1,
        description="the drivers' constant awareness (SUMO initialAwareness = minAwareness); "
        "1: perfect perception, no device [-]",
    )
    free_speed_error: float = Field(
        0.0, ge=0, description="error of the perceived own speed (freeSpeedErrorCoefficient) [-]"
    )
    headway_error: float = Field(
        0.75, ge=0, description="error of the perceived gap (headwayErrorCoefficient) [-]"
    )
    speed_difference_error: float = Field(
        0.15,
        ge=0,
        description="error of the perceived speed difference (speedDifferenceErrorCoefficient) [-]",
    )
    error_time_scale: float = Field(
        100.0, gt=0, description="time scale of the error process (errorTimeScaleCoefficient) [s]"
    )
    error_noise_intensity: float = Field(
        0.2, ge=0, description="intensity of the error process (errorNoiseIntensityCoefficient) [-]"
    )

    @property
    def perceives_imperfectly(self) -> bool:
        """Whether HDVs get the driver-state device."""
        return self.awareness < 1


HDV_MODELS = ("W99", "IDM", "EIDM", "Krauss")
"""The car-following models HDVs (and CAVs between zones) may drive."""


class Vehicles(_Frozen):
    """Limits and car-following of every vehicle (double integrator, study.md section 2)."""

    length_m: float = Field(5.0, gt=0, description="vehicle length [m]")
    u_max_mps2: float = Field(1.5, gt=0, description="maximum acceleration u_max [m/s^2]")
    u_min_mps2: float = Field(
        -3.0, lt=0, description="minimum acceleration u_min (braking) [m/s^2]"
    )
    emergency_decel_mps2: float = Field(
        9.0, gt=0, description="emergency deceleration SUMO may use to avoid a collision [m/s^2]"
    )
    v_min_mps: float = Field(5.0, gt=0, description="minimum speed v_min in control zones [m/s]")
    gamma_m: float = Field(1.5, ge=0, description="standstill distance gamma of delta [m]")
    phi_s: float = Field(
        1.2, gt=0, description="safe time headway phi of delta = gamma + phi v [s]"
    )
    speed_factor_sd: float = Field(
        0.1,
        ge=0,
        le=0.4,
        description="standard deviation of the HDVs' desired-speed factor (mean 1, truncated to "
        "+-2 sd, so at least 0.2); CAVs always use 1 [-]",
    )
    cav_cc1_s: float | None = Field(
        None,
        ge=0,
        description="W99 CC1 headway of CAVs between control zones; empty: phi, so that CAVs "
        "keep delta and enter control zones at a gap their plans can keep [s]",
    )
    hdv_creep_guard: bool = Field(
        True,
        description="hold an HDV at a standstill when SUMO's W99 would let it creep into a "
        "stopped leader (rolling at constant speed under 1 m/s with a gap below CC0 + 0.1 m); "
        "an artefact of SUMO's W99 regime A that VISSIM drivers do not have, so it acts only "
        "with hdv_model = 'W99'. CAVs driving their car-following model (between zones, and "
        "switched ones inside a zone) always get the guard (within gamma + 1 m)",
    )
    cav_decel_mps2: float = Field(
        2.4,
        gt=0,
        description="deceleration with which CAVs on their way to the speed reduction zone "
        "(from the merging zone before it) anticipate its lower limit; below |u_min| so they "
        "enter the SRZ control zone in a feasible state (feasibility enforcement). Elsewhere "
        "outside their plans CAVs decelerate at |u_min| like HDVs [m/s^2]",
    )
    hdv_model: Literal["W99", "IDM", "EIDM", "Krauss"] = Field(
        "W99",
        description="car-following model of HDVs, and of CAVs between zones (with headway phi, "
        "standstill gap gamma, deceleration |u_min| and no errors); its parameters are in "
        "the section of that name",
    )
    w99: Wiedemann99 = Field(default_factory=Wiedemann99, description="W99 parameters")
    idm: IDM = Field(default_factory=IDM, description="IDM parameters (hdv_model = 'IDM')")
    eidm: EIDM = Field(default_factory=EIDM, description="EIDM parameters (hdv_model = 'EIDM')")
    krauss: Krauss = Field(
        default_factory=Krauss, description="Krauss parameters (hdv_model = 'Krauss')"
    )
    imperfection: HumanImperfection = Field(
        default_factory=HumanImperfection,
        description="imperfect perception of HDVs by SUMO's driver-state device (off by default)",
    )
    timegap_minor_s: float = Field(
        1.0,
        ge=0,
        description="time gap an HDV on a minor road (the ramp, a roundabout entry) accepts "
        "before a vehicle of the major road (SUMO jmTimegapMinor; its default) [s]",
    )
    impatience: float = Field(
        0.0,
        ge=0,
        le=1,
        description="how much a waiting HDV lets major-road drivers brake for it (SUMO "
        "impatience; its default 0: not at all) [-]",
    )

    @property
    def hdv_parameters(self) -> Wiedemann99 | IDM | EIDM | Krauss:
        """The parameter section of the chosen HDV model."""
        return {"W99": self.w99, "IDM": self.idm, "EIDM": self.eidm, "Krauss": self.krauss}[
            self.hdv_model
        ]

    @property
    def hdv_min_gap_m(self) -> float:
        """The HDVs' standstill gap (SUMO minGap) of the chosen model [m]."""
        m = self.hdv_parameters
        return m.cc0_m if isinstance(m, Wiedemann99) else m.min_gap_m

    @model_validator(mode="after")
    def _gentler_srz_approach(self) -> Vehicles:
        for name, model in (("idm", self.idm), ("eidm", self.eidm)):
            if model.decel_mps2 > -self.u_min_mps2:
                raise ValueError(
                    f"{name}.decel_mps2 = {model.decel_mps2:g} must not exceed |u_min_mps2| = "
                    f"{-self.u_min_mps2:g}"
                )
        if self.cav_decel_mps2 > -self.u_min_mps2:
            raise ValueError(
                f"cav_decel_mps2 = {self.cav_decel_mps2:g} must not exceed |u_min_mps2| = "
                f"{-self.u_min_mps2:g}: it is the gentler deceleration on the way to the SRZ"
            )
        return self


class VolumeLevel(_Frozen):
    """Hourly demand of one volume level."""

    main_vph: float = Field(gt=0, description="arrivals on the test route [veh/h]")
    adjacent_vph: float = Field(
        ge=0, description="arrivals on the adjacent roads, ramp and roundabout together [veh/h]"
    )


def _default_volumes() -> dict[str, VolumeLevel]:
    return {
        "high": VolumeLevel(main_vph=500, adjacent_vph=800),
        "medium": VolumeLevel(main_vph=400, adjacent_vph=600),
        "low": VolumeLevel(main_vph=300, adjacent_vph=400),
    }


class Demand(_Frozen):
    """Poisson arrivals per road and how vehicles enter the network."""

    volumes: dict[str, VolumeLevel] = Field(
        default_factory=_default_volumes, description="volume levels by name"
    )
    ramp_share: float = Field(
        0.5, ge=0, le=1, description="share of the adjacent volume that uses the on-ramp [-]"
    )
    ramp_leaves_before_roundabout: bool = Field(
        False,
        description="whether the ramp's vehicles leave the corridor at the end of the speed "
        "reduction zone (their route ends there, as if onto an off-ramp whose geometry is not "
        "modelled), so that only the test route's vehicles enter the roundabout from the west; "
        "false: they continue through the roundabout to the test route's end, as in the study",
    )
    depart_speed: Literal["max", "desired", "avg", "last", "speedLimit"] = Field(
        "max",
        description="SUMO departSpeed: 'max' enters as fast as the gap ahead safely allows, "
        "as a driver joining the road would",
    )
    depart_pos: Literal["base", "last", "free", "random_free"] = Field(
        "base", description="SUMO departPos on the first edge of each road"
    )


class Simulation(_Frozen):
    """Time stepping of the simulator."""

    step_s: float = Field(0.1, gt=0, le=1, description="simulation step [s]")


SUMO_EMISSION_MODELS = ("HBEFA", "HBEFA3", "HBEFA4", "PHEMlight", "PHEMlight5")
"""The SUMO emission models whose classes `Fuel.sumo_emission_class` may name."""


class Fuel(_Frozen):
    """The Kamal et al. (2013) fuel-rate polynomial (models.md 3), integrated every step.

    f = b0 + b1 v + b2 v^2 + b3 v^3 + u (c0 + c1 v + c2 v^2) [mL/s]; with ``gate_braking``
    the acceleration term counts only while accelerating (u > 0).
    """

    model: Literal["kamal2013"] = Field("kamal2013", description="fuel-rate model")
    gate_braking: bool = Field(
        True,
        description="count the acceleration term only for u > 0 (false: for every u, so "
        "hard braking can give a negative rate)",
    )
    b0_ml_per_s: float = Field(0.1569, description="b0, idle rate [mL/s]")
    b1_ml_per_m: float = Field(2.450e-2, description="b1 [mL/m]")
    b2_ml_s_per_m2: float = Field(-7.415e-4, description="b2 [mL s/m^2]")
    b3_ml_s2_per_m3: float = Field(5.975e-5, description="b3 [mL s^2/m^3]")
    c0_ml_s_per_m: float = Field(0.07224, description="c0 [mL s/m]")
    c1_ml_s2_per_m2: float = Field(9.681e-2, description="c1 [mL s^2/m^2]")
    c2_ml_s3_per_m3: float = Field(1.075e-3, description="c2 [mL s^3/m^3]")
    sumo_emission_class: str = Field(
        "HBEFA4/PC_petrol_Euro-4",
        description="SUMO emission class of every vehicle, for a second, independent fuel "
        "estimate by SUMO's emissions device (vehicles.parquet fuel_sumo_ml): a petrol "
        "passenger car of Euro 4, SUMO's default class and of the age of the car Kamal's "
        "coefficients were fitted to; empty: no second estimate",
    )

    @field_validator("sumo_emission_class")
    @classmethod
    def _sumo_class(cls, value: str) -> str:
        model, _, name = value.partition("/")
        if value and (model not in SUMO_EMISSION_MODELS or not name):
            raise ValueError(
                f"must be empty or <model>/<class> with a model of SUMO's "
                f"({', '.join(SUMO_EMISSION_MODELS)}), e.g. HBEFA4/PC_petrol_Euro-4"
            )
        return value


Policy = Literal["full", "legacy"]
"""The coordination policies (`Coordination.policy`)."""


class Coordination(_Frozen):
    """How CAVs are coordinated in their control zones (README, "Coordination")."""

    # fields added later, at the values that reproduce the behaviour before them: at these
    # values they are left out of the scenario's hash, so runs made before them keep theirs
    # (at their defaults the runs differ, and so does the hash)
    BEFORE: ClassVar[dict[str, object]] = {
        "meter_next_zone": False,
        "meter_slack_s": 1.0,
        "minor_gives_way": False,
        "speed_up_to_cross": False,
        "accelerate_through": False,
    }

    policy: Policy = Field(
        "full",
        description="'full': a planned CAV behind a CAV on a compatible plan keeps its plan, "
        "CAVs that left a plan plan again when they can, the crossing order changes instead of "
        "leaving a CAV without a plan, and CAVs arrive at a zone with a gap of delta; 'legacy': "
        "the rule of cavcoord 0.1, a CAV leaves its plan for the rest of the zone as soon as "
        "the gap to any vehicle ahead is at most delta",
    )
    leader_tolerance_m: float = Field(
        0.5,
        gt=0,
        description="how far a CAV may fall behind the trajectory it announced before the CAV "
        "behind it stops relying on that trajectory ('full' policy) [m]",
    )
    crossing_speed_mps: float = Field(
        20.0,
        ge=0,
        description="the speed a CAV crosses a merging zone without a speed cap (the merge, the "
        "roundabout) with at least, where its limits allow: a plan whose energy-optimal "
        "free terminal speed is lower ends at this speed instead ('full' policy; 0: the "
        "study's free terminal speed everywhere) [m/s]",
    )
    priority_slow_down: bool = Field(
        True,
        description="a CAV of a zone's priority approach that cannot wait within its control "
        "zone at its speed limit (the merge's main road at 40 m/s) slows down before that "
        "zone, when a vehicle of the other approach is upstream of the merging zone or the "
        "vehicle ahead is slower, to the speed from which it can slow to v_min within the "
        "zone at u_min (30.4 m/s), and the zone is scheduled FIFO ('full' policy; false: such "
        "CAVs keep their limit, and the other approach leaves room for them and lets them go "
        "first where they can, the order used from 2026-12-13 to 2026-12-18)",
    )
    minor_gives_way: bool = Field(
        True,
        description="a CAV of a zone's minor approach (ramp, roundabout entry) that follows no "
        "plan is held short of the merging zone while a planned CAV of the priority approach "
        "may cross near its passage, and those CAVs do not yield to it ('full' policy)",
    )
    speed_up_to_cross: bool = Field(
        True,
        description="a CAV that enters a control zone slower than the crossing speed (behind a "
        "queue) may speed up in the zone to cross the merging zone at that speed where its "
        "limits allow, and is scheduled from the earliest arrival that allows; false: it "
        "crosses at most at its entry speed ('full' policy)",
    )
    accelerate_through: bool = Field(
        True,
        description="a CAV that crosses the merge's or the roundabout's merging zone slower than "
        "the speed after it accelerates at u_max from its merging time on, and the headways "
        "are the time its announced trajectory takes to clear the zone; false: it crosses at "
        "its terminal speed, as study.md 4.4 says ('full' policy)",
    )
    meter_next_zone: bool = Field(
        True,
        description="a CAV entering a zone whose next zone has conflicting approaches (the SRZ "
        "before the roundabout) merges no earlier than lets it reach the next merging zone "
        "when that zone's queue is clear, so that it takes its wait where it costs no "
        "capacity ('full' policy)",
    )
    meter_slack_s: float = Field(
        1.0,
        ge=0,
        le=30,
        description="how much earlier than the next zone's queue clears a metered CAV may "
        "arrive there (`meter_next_zone`) [s]",
    )


class Communication(_Frozen):
    """Imperfect communication between the coordinator and the CAVs (issue 14; off by
    default): what the CAVs learn of the human drivers' positions and speeds arrives late,
    noisy, or not at all, and so (with ``coordinator_messages``) do the coordinator's answers
    to the CAVs (`cavcoord.control.communication`). Every fault is bounded, and with
    ``margins`` the CAVs' yield checks widen with the declared bounds."""

    delay_s: float = Field(
        0.0, ge=0, le=5, description="fixed delay between a measurement and its use [s]"
    )
    delay_jitter_s: float = Field(
        0.0,
        ge=0,
        le=5,
        description="a random extra delay per message, uniform between 0 and this [s]",
    )
    position_noise_m: float = Field(
        0.0, ge=0, le=20, description="standard deviation of the measured HDV positions [m]"
    )
    speed_noise_mps: float = Field(
        0.0, ge=0, le=10, description="standard deviation of the measured HDV speeds [m/s]"
    )
    noise_bound_sigmas: float = Field(
        3.0, gt=0, le=10, description="the Gaussian noise is cut off at this many deviations"
    )
    loss: float = Field(
        0.0, ge=0, lt=1, description="probability that a step's message is lost (none hears it)"
    )
    max_losses_in_a_row: int = Field(
        10, ge=0, le=100, description="after this many lost messages the next one arrives"
    )
    margins: bool = Field(
        True,
        description="the yield checks allow for the declared bounds (false: they take the "
        "measurements as exact, for the mutation check)",
    )
    coordinator_messages: bool = Field(
        True,
        description="the coordinator's answers to the CAVs (a plan on zone entry, coordination "
        "regained) are delayed and lost like the reports of the HDVs (false: they are exact)",
    )

    @property
    def perfect(self) -> bool:
        """Whether the CAVs know the HDVs' states exactly and at once (the study's
        Assumption 1)."""
        return not (
            self.delay_s or self.delay_jitter_s or self.position_noise_m
            or self.speed_noise_mps or self.loss
        )  # fmt: skip

    @property
    def delays_answers(self) -> bool:
        """Whether the coordinator's answers to the CAVs take time or may be lost (noise does
        not reach them: a CAV plans from its own exact state)."""
        return self.coordinator_messages and bool(self.delay_s or self.delay_jitter_s or self.loss)


class Scenario(_Frozen):
    """One corridor with its vehicles and demand."""

    name: str = Field(min_length=1, description="short name of the scenario")
    description: str = Field("", description="what the scenario represents")
    merge: OnRampMerge = Field(default_factory=OnRampMerge, description="z = 1, on-ramp merge")
    speed_reduction: SpeedReductionZone = Field(
        default_factory=SpeedReductionZone, description="z = 2, speed reduction zone"
    )
    roundabout: Roundabout = Field(default_factory=Roundabout, description="z = 3, roundabout")
    vehicles: Vehicles = Field(default_factory=Vehicles, description="vehicle limits and models")
    demand: Demand = Field(default_factory=Demand, description="traffic demand")
    simulation: Simulation = Field(default_factory=Simulation, description="time stepping")
    fuel: Fuel = Field(default_factory=Fuel, description="fuel consumption model")
    coordination: Coordination = Field(
        default_factory=Coordination, description="the coordination policy of the CAVs"
    )
    communication: Communication = Field(
        default_factory=Communication,
        description="imperfect communication of the HDVs' states to the CAVs (off by default)",
    )

    @model_validator(mode="after")
    def _whole_action_step(self) -> Scenario:
        action = self.vehicles.imperfection.action_step_s
        step = self.simulation.step_s
        if action is not None and abs(action / step - round(action / step)) > 1e-9:
            raise ValueError(
                f"vehicles.imperfection.action_step_s = {action:g} must be a whole number of "
                f"simulation steps ({step:g} s)"
            )
        return self

    @model_validator(mode="after")
    def _ordered_layout(self) -> Scenario:
        m, s, r = self.merge, self.speed_reduction, self.roundabout
        checks = [
            (
                m.merge_position_m - m.control_zone_length_m >= 0,
                "merge.control_zone_length_m must fit between the corridor start and "
                "merge.merge_position_m",
            ),
            (
                m.merge_position_m + m.merging_zone_length_m
                <= s.start_position_m - s.control_zone_length_m,
                "the merge's merging zone must end before the SRZ control zone starts "
                "(speed_reduction.start_position_m - speed_reduction.control_zone_length_m)",
            ),
            (
                s.start_position_m + s.length_m <= r.entry_position_m - r.control_zone_length_m,
                "the speed reduction zone must end before the roundabout control zone starts "
                "(roundabout.entry_position_m - roundabout.control_zone_length_m)",
            ),
            (
                r.merging_zone_length_m < math.pi * r.radius_m / 2,
                "roundabout.merging_zone_length_m must be shorter than a quarter of the circle",
            ),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)
        # A CAV entering the roundabout's control zone at its speed limit must be able to
        # slow to v_min before the merging zone, as the plans' slowest trajectory does; in a
        # shorter zone CAVs that enter fast get no plan and reach the junction too fast to
        # give way (a generated corridor with 18.75 m had four collisions in two minutes).
        # Nothing slows CAVs before this zone; at the merge the main road slows to a speed
        # worked out from the zone's length and the ramp is capped likewise.
        v = self.vehicles
        needed = (r.speed_limit_mps**2 - v.v_min_mps**2) / (-2.0 * v.u_min_mps2)
        if r.control_zone_length_m < needed - 1e-9:
            raise ValueError(
                f"roundabout.control_zone_length_m = {r.control_zone_length_m:g} is shorter "
                f"than the {needed:.4g} m in which a CAV entering at the roundabout's speed "
                f"limit ({r.speed_limit_mps:g} m/s) slows to vehicles.v_min_mps "
                f"({v.v_min_mps:g} m/s) at vehicles.u_min_mps2 ({v.u_min_mps2:g} m/s^2)"
            )
        # A human driver is seen once it is in the merge's control zone; a ramp CAV already
        # committed to the merging zone then relies on it braking, so it must be able to stop
        # within the zone from the main road's limit at its emergency deceleration (a
        # generated corridor with a 39.8 m zone had two collisions in two minutes at 50 %,
        # with 60 m one in ten minutes; from 75 m none on three seeds).
        m = self.merge
        needed = m.speed_limit_mps**2 / (2.0 * v.emergency_decel_mps2)
        if m.control_zone_length_m < needed - 1e-9:
            raise ValueError(
                f"merge.control_zone_length_m = {m.control_zone_length_m:g} is shorter than "
                f"the {needed:.4g} m in which a driver at the main road's speed limit "
                f"({m.speed_limit_mps:g} m/s) stops at vehicles.emergency_decel_mps2 "
                f"({v.emergency_decel_mps2:g} m/s^2)"
            )
        return self

    # --- derived geometry (nominal; the built network is measured in network.py) ---

    @property
    def test_route_length_m(self) -> float:
        """Nominal length of the test route: entry position + half circle + exit [m]."""
        r = self.roundabout
        return r.entry_position_m + math.pi * r.radius_m + r.exit_length_m

    def zones(self) -> list[Zone]:
        """The three scenario zones with their control and merging intervals (nominal)."""
        m, s, r = self.merge, self.speed_reduction, self.roundabout
        return [
            Zone(
                index=1,
                name="merge",
                kind="merge",
                control_start_m=m.merge_position_m - m.control_zone_length_m,
                merge_start_m=m.merge_position_m,
                merge_end_m=m.merge_position_m + m.merging_zone_length_m,
                speed_limit_mps=m.speed_limit_mps,
            ),
            Zone(
                index=2,
                name="speed_reduction",
                kind="speed_reduction",
                control_start_m=s.start_position_m - s.control_zone_length_m,
                merge_start_m=s.start_position_m,
                merge_end_m=s.start_position_m + s.length_m,
                speed_limit_mps=s.speed_limit_mps,
            ),
            Zone(
                index=3,
                name="roundabout",
                kind="roundabout",
                control_start_m=r.entry_position_m - r.control_zone_length_m,
                merge_start_m=r.entry_position_m,
                merge_end_m=r.entry_position_m + r.merging_zone_length_m,
                speed_limit_mps=r.speed_limit_mps,
            ),
        ]

    def speed_limits(self) -> list[tuple[float, float, float]]:
        """Nominal speed limits along the test route as (start_m, end_m, limit_mps)."""
        m, s, r = self.merge, self.speed_reduction, self.roundabout
        return [
            (0.0, s.start_position_m, m.speed_limit_mps),
            (s.start_position_m, s.start_position_m + s.length_m, s.speed_limit_mps),
            (s.start_position_m + s.length_m, self.test_route_length_m, r.speed_limit_mps),
        ]

    def content_hash(self) -> str:
        """SHA-256 of the scenario's canonical JSON (stable across runs and machines)."""
        data = self.model_dump(mode="json")
        if self.communication == Communication():
            # (left out at its defaults: the section came later, and every run before it
            # keeps its identity)
            data.pop("communication")
        for name, before in Coordination.BEFORE.items():
            if getattr(self.coordination, name) == before:
                data["coordination"].pop(name)
        text = json.dumps(data, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


class Zone(_Frozen):
    """A scenario zone as corridor intervals: control zone then merging zone [m]."""

    index: int
    name: str
    kind: Literal["merge", "speed_reduction", "roundabout"]
    control_start_m: float
    merge_start_m: float
    merge_end_m: float
    speed_limit_mps: float

    @property
    def control_length_m(self) -> float:
        return self.merge_start_m - self.control_start_m

    @property
    def merging_length_m(self) -> float:
        return self.merge_end_m - self.merge_start_m


# ---------------------------------------------------------------------------- loading


def builtin_names(folder: str) -> list[str]:
    """Names of the TOML files shipped in a package folder ("scenarios", "studies")."""
    files = resources.files("cavcoord") / folder
    return sorted(p.name.removesuffix(".toml") for p in files.iterdir() if p.name.endswith(".toml"))


def builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped with the package."""
    return builtin_names("scenarios")


def read_toml_spec(
    spec: str | Path, folder: str, what: str, error: type[Exception]
) -> tuple[dict, str, Path | None]:
    """A built-in name (from ``folder``) or a TOML file, parsed: (data, source, file's folder).

    Errors are one sentence of type ``error``; ``what`` names the kind ("scenario", "study").
    """
    path = Path(spec)
    names = builtin_names(folder)
    if not path.suffix and str(spec) in names:
        text = (resources.files("cavcoord") / folder / f"{spec}.toml").read_text()
        source, base = f"built-in {what} '{spec}'", None
    else:
        try:
            found = bool(path.suffix) or path.exists()
            if not found:
                raise error(
                    f"unknown {what} '{spec}': give a TOML file or one of {', '.join(names)}."
                )
            if not path.exists():
                raise error(f"{what} file {path} does not exist.")
            if not path.is_file():
                raise error(f"{what} file {path} is not a regular file.")
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError as exc:
            raise error(
                f"{what} file {path} is not UTF-8 text (TOML files are): byte "
                f"0x{exc.object[exc.start]:02x} at offset {exc.start}."
            ) from None
        except OSError as exc:  # no permission, a name too long, ...
            reason = (exc.strerror or str(exc)).rstrip(".")
            raise error(f"{what} file {path} cannot be read: {reason}.") from None
        source, base = str(path), path.parent
    try:
        return tomllib.loads(text), source, base
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{source} is not valid TOML: {exc}.") from None
    except RecursionError:
        raise error(f"{source} nests its tables or arrays too deeply to be read.") from None


def _format_location(loc: tuple) -> str:
    return ".".join(str(part) for part in loc) if loc else "(top level)"


def _describe_error(error: dict) -> str:
    kind = error["type"]
    key = _format_location(error["loc"])
    if kind == "extra_forbidden":
        return f"unknown key '{key}'"
    if kind == "missing":
        return f"missing key '{key}'"
    ctx = error.get("ctx", {})
    bounds = {
        "greater_than": "greater than {gt}",
        "greater_than_equal": "at least {ge}",
        "less_than": "less than {lt}",
        "less_than_equal": "at most {le}",
    }
    if kind in bounds:
        allowed = bounds[kind].format(**ctx)
        return f"'{key}' is {error.get('input')!r} but must be {allowed}"
    if kind == "literal_error":
        return f"'{key}' is {error.get('input')!r} but must be one of {ctx.get('expected')}"
    if kind == "value_error":
        message = str(ctx.get("error", error["msg"]))
        return message if not error["loc"] else f"'{key}': {message}"
    return f"'{key}' is {error.get('input')!r}: {error['msg'].lower()}"


def validate_model(
    model: type[ModelT], data: dict, source: str, error: type[Exception] = ScenarioError
) -> ModelT:
    """Validate a parsed mapping into ``model``; the error is one sentence naming source and key."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        more = len(exc.errors()) - 1
        suffix = f" (and {more} more problem{'s' if more > 1 else ''})" if more else ""
        raise error(f"{source}: {_describe_error(first)}{suffix}.") from None


def scenario_from_dict(data: dict, source: str) -> Scenario:
    """Validate a parsed scenario mapping; errors name the source and the key."""
    return validate_model(Scenario, data, source)


def load_scenario(spec: str | Path | None = None) -> Scenario:
    """Load a built-in scenario by name, or a TOML file by path (default: ``mcity``)."""
    data, source, _ = read_toml_spec(
        "mcity" if spec is None else spec, "scenarios", "scenario", ScenarioError
    )
    return scenario_from_dict(data, source)


POLICIES: tuple[str, ...] = get_args(Policy)


def with_policy(scenario: Scenario, policy: str | None) -> Scenario:
    """The scenario with another coordination policy (``None``: unchanged)."""
    if policy is None or policy == scenario.coordination.policy:
        return scenario
    if policy not in POLICIES:
        raise ScenarioError(
            f"unknown coordination policy '{policy}': choose one of {', '.join(POLICIES)}."
        )
    return _apply_settings(scenario, [(["coordination", "policy"], policy, "--policy")], "--policy")


def with_settings(scenario: Scenario, settings: Sequence[str] | None) -> Scenario:
    """The scenario with command-line settings ``SECTION.KEY=VALUE`` (``--set``) applied, each
    validated like the scenario file: the value is read as a TOML value (a number, a quoted
    string, true / false, an array) or, if it is none, as a bare string; the key may be nested
    (``vehicles.w99.cc1_s=1.2``). A malformed setting or an unknown key is one sentence."""
    if not settings:
        return scenario
    items = []
    for setting in settings:
        key, equals, text = setting.partition("=")
        path = [part.strip() for part in key.split(".")]
        if not equals or len(path) < 2 or not all(path):
            raise ScenarioError(
                f"--set '{setting}' must be SECTION.KEY=VALUE, e.g. "
                "--set coordination.crossing_speed_mps=15."
            )
        try:
            value = tomllib.loads(f"value = {text.strip()}")["value"]
        except tomllib.TOMLDecodeError:
            value = text.strip()
        if isinstance(value, dict):
            raise ScenarioError(
                f"--set '{setting}': set one field at a time (SECTION.KEY=VALUE), not a table."
            )
        items.append((path, value, f"--set '{setting}'"))
    return _apply_settings(scenario, items, "--set")


def with_overrides_table(scenario: Scenario, table: dict, source: str) -> Scenario:
    """The scenario with a table of overrides applied (a study variant's ``set``): keys are
    dotted paths (``"vehicles.hdv_model" = "IDM"``) or nested tables, as TOML writes them;
    validated like the scenario file, errors name ``source``."""
    items = []

    def walk(node: dict, prefix: list[str]) -> None:
        for key, value in node.items():
            path = [*prefix, *(part.strip() for part in str(key).split("."))]
            if isinstance(value, dict):
                walk(value, path)
            elif len(path) < 2 or not all(path):
                raise ScenarioError(
                    f"{source}: '{'.'.join(path)}' must be SECTION.KEY, e.g. "
                    '"vehicles.hdv_model".'
                )
            else:
                items.append((path, value, f"{source}: '{'.'.join(path)}'"))

    walk(table, [])
    return _apply_settings(scenario, items, source)


def _apply_settings(
    scenario: Scenario, items: Sequence[tuple[list[str], object, str]], source: str
) -> Scenario:
    """Set each (path, value) in the scenario's data and validate the result; ``label``, the
    third item, names the setting in errors about its path."""
    data = scenario.model_dump(mode="json")
    for path, value, label in items:
        node = data
        for i, part in enumerate(path[:-1]):
            child = node.get(part)
            if not isinstance(child, dict):
                where = ".".join(path[: i + 1])
                sections = ", ".join(k for k, v in data.items() if isinstance(v, dict))
                raise ScenarioError(
                    f"{label}: '{where}' is not a section of the scenario "
                    f"(its sections: {sections})."
                )
            node = child
        node[path[-1]] = value
    return scenario_from_dict(data, source)


def scenario_to_toml(scenario: Scenario) -> str:
    """The resolved scenario as TOML that loads back to an equal scenario."""
    data = scenario.model_dump(mode="json", exclude_none=True)
    return tomli_w.dumps(data)


def field_docs(model: type[BaseModel] = Scenario, prefix: str = "") -> dict[str, str]:
    """Every field of the scenario model with its description (for docs and tests)."""
    out: dict[str, str] = {}
    for name, info in model.model_fields.items():
        key = f"{prefix}{name}"
        out[key] = info.description or ""
        annotation = info.annotation
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            out.update(field_docs(annotation, key + "."))
    return out
