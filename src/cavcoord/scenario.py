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
from typing import Annotated, ClassVar, Literal, TypeVar, get_args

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


class _RoundaboutGeometry(_Frozen):
    """A single-lane roundabout; entries yield to circulating traffic.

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
    def _adjacent_passes_entry(self) -> _RoundaboutGeometry:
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


class Roundabout(_RoundaboutGeometry):
    """Section z = 3 of the three-section layout: the roundabout, last on the test route."""

    exit_length_m: float = Field(
        120.0, gt=0, description="length of the test route after the roundabout's east exit [m]"
    )


# ----------------------------------------------------------------------- zones of a corridor

ZONE_NAME = r"^[A-Za-z][A-Za-z0-9_-]*$"
"""Zone and road names: they become SUMO edge and vehicle ids (``<road>.<k>``)."""

RoadVolumes = dict[str, float]
"""A road's arrivals per volume level (the levels of ``demand.volumes``) [veh/h]."""


def _road_volumes(description: str) -> RoadVolumes:
    return Field(default_factory=dict, description=description)


class _Roads:
    """A zone's roads, the ones that join or cross the test route there."""

    def road_fields(self) -> list[tuple[str, str]]:
        """Each road's name and the field that holds its arrivals per volume level."""
        raise NotImplementedError

    def roads(self) -> list[tuple[str, RoadVolumes]]:
        """Each road's name and its arrivals per volume level [veh/h]."""
        return [(road, getattr(self, field)) for road, field in self.road_fields()]


class MergeZone(_Roads, OnRampMerge):
    """An on-ramp merge in a corridor: the ramp's road joins the test route at its merge point
    (and stays on it to the end of the route, or leaves after ``ramp_leaves_after``)."""

    kind: Literal["merge"] = "merge"
    name: str = Field("merge", pattern=ZONE_NAME, description="the zone's name (unique)")
    road: str | None = Field(
        None,
        pattern=ZONE_NAME,
        description="name of the ramp's road (its vehicles are <road>.<k>); empty: <name>_ramp",
    )
    ramp_vph: RoadVolumes = _road_volumes("arrivals on the ramp per volume level [veh/h]")
    ramp_leaves_after: str | None = Field(
        None,
        description="name of a later zone after which the ramp's vehicles leave the corridor "
        "(as if onto an off-ramp that is not modelled); empty: they drive to the route's end",
    )

    @property
    def road_name(self) -> str:
        return self.road or f"{self.name}_ramp"

    def road_fields(self) -> list[tuple[str, str]]:
        return [(self.road_name, "ramp_vph")]


class SpeedReduction(_Roads, SpeedReductionZone):
    """A speed reduction zone in a corridor (no crossing traffic, no road of its own)."""

    kind: Literal["speed_reduction"] = "speed_reduction"
    name: str = Field("speed_reduction", pattern=ZONE_NAME, description="the zone's name (unique)")

    def road_fields(self) -> list[tuple[str, str]]:
        return []


class RoundaboutZone(_Roads, _RoundaboutGeometry):
    """A single-lane roundabout in a corridor, with its adjacent road (the test route goes
    straight through it, west to east)."""

    kind: Literal["roundabout"] = "roundabout"
    name: str = Field("roundabout", pattern=ZONE_NAME, description="the zone's name (unique)")
    road: str | None = Field(
        None,
        pattern=ZONE_NAME,
        description="name of the adjacent road (its vehicles are <road>.<k>); empty: <name>_road",
    )
    adjacent_vph: RoadVolumes = _road_volumes(
        "arrivals on the adjacent road per volume level [veh/h]"
    )

    @property
    def road_name(self) -> str:
        return self.road or f"{self.name}_road"

    def road_fields(self) -> list[tuple[str, str]]:
        return [(self.road_name, "adjacent_vph")]


SIDE_ARMS = ("north", "south")
"""The arms of a signal-free intersection that side roads come from (the test route runs west
to east through it)."""


class IntersectionZone(_Roads, _Frozen):
    """A signal-free single-lane intersection in a corridor: the test route goes straight
    through, west to east; side roads come from the north and the south arm and cross it to
    the opposite arm, or (at a T, one side arm) turn onto it towards the east. Human drivers
    follow SUMO's rules: with ``right_of_way = "main"`` the test route is the priority road and
    the side roads yield; with ``"all_way"`` every approach stops and goes in turn (SUMO's
    all-way stop). The merging zone is the junction's conflict area on each approach."""

    kind: Literal["intersection"] = "intersection"
    name: str = Field("intersection", pattern=ZONE_NAME, description="the zone's name (unique)")
    position_m: float = Field(
        gt=0, description="corridor position where the test route enters the junction [m]"
    )
    merging_zone_length_m: float = Field(
        20.0,
        gt=0,
        description="length S of the merging (conflict) zone from each approach's junction "
        "entry: the junction (14.4 m across two single-lane side roads) and a vehicle length "
        "[m]",
    )
    control_zone_length_m: float = Field(
        150.0, gt=0, description="length L of the control zone upstream of the junction [m]"
    )
    speed_limit_mps: float = Field(
        25.0,
        gt=0,
        description="speed limit of the road to the junction and of the side roads [m/s]",
    )
    right_of_way: Literal["main", "all_way"] = Field(
        "main",
        description="'main': the test route is the priority road, the side roads yield "
        "(SUMO priority junction); 'all_way': every approach stops (SUMO allway_stop)",
    )
    north: Literal["none", "cross", "turn"] = Field(
        "cross",
        description="the north arm's side road: 'cross' drives through to the south arm, "
        "'turn' turns onto the test route (east; a T, no other arm), 'none': no north arm",
    )
    south: Literal["none", "cross", "turn"] = Field(
        "none", description="the south arm's side road, as ``north``"
    )
    north_road: str | None = Field(
        None, pattern=ZONE_NAME, description="name of the north road; empty: <name>_north"
    )
    south_road: str | None = Field(
        None, pattern=ZONE_NAME, description="name of the south road; empty: <name>_south"
    )
    north_vph: RoadVolumes = _road_volumes("arrivals on the north road per volume level [veh/h]")
    south_vph: RoadVolumes = _road_volumes("arrivals on the south road per volume level [veh/h]")
    side_length_m: float = Field(
        200.0, gt=0, description="length of each side road before and after the junction [m]"
    )
    side_visibility_m: float = Field(
        50.0,
        gt=0,
        description="distance before the junction from which side-road drivers see the test "
        "route's traffic (SUMO connection visibility) [m]",
    )

    @model_validator(mode="after")
    def _arms(self) -> IntersectionZone:
        arms = {arm: getattr(self, arm) for arm in SIDE_ARMS}
        present = [arm for arm, movement in arms.items() if movement != "none"]
        if not present:
            raise ValueError("an intersection needs a side road (north or south)")
        if "turn" in arms.values() and len(present) > 1:
            raise ValueError(
                "a side road that turns onto the test route makes a T: the other arm must be 'none'"
            )
        for arm in SIDE_ARMS:
            if arms[arm] == "none" and getattr(self, f"{arm}_vph"):
                raise ValueError(f"{arm}_vph is given but the {arm} arm is 'none'")
        return self

    @property
    def arms(self) -> list[str]:
        """The side arms that have a road."""
        return [arm for arm in SIDE_ARMS if getattr(self, arm) != "none"]

    def road_of(self, arm: str) -> str:
        return getattr(self, f"{arm}_road") or f"{self.name}_{arm}"

    @property
    def turns(self) -> bool:
        """Whether its side road turns onto the test route (a T; the approaches then share the
        test route's lane after the junction)."""
        return any(getattr(self, arm) == "turn" for arm in SIDE_ARMS)

    def road_fields(self) -> list[tuple[str, str]]:
        return [(self.road_of(arm), f"{arm}_vph") for arm in self.arms]


AnyZone = MergeZone | SpeedReduction | RoundaboutZone | IntersectionZone
ZoneSpec = Annotated[AnyZone, Field(discriminator="kind")]
"""One zone of a corridor, told apart by its ``kind``."""
ZoneKind = Literal["merge", "speed_reduction", "roundabout", "intersection"]


def zone_entry_m(zone: AnyZone) -> float:
    """Corridor position where the test route enters a zone's junction (merge point, start of
    the reduced limit, the roundabout's yield line) [m]."""
    if isinstance(zone, MergeZone):
        return zone.merge_position_m
    if isinstance(zone, SpeedReduction):
        return zone.start_position_m
    if isinstance(zone, IntersectionZone):
        return zone.position_m
    return zone.entry_position_m


def zone_merging_length_m(zone: AnyZone) -> float:
    """Length of a zone's merging zone (the SRZ's reduced section) [m]."""
    return zone.length_m if isinstance(zone, SpeedReduction) else zone.merging_zone_length_m


def zone_exit_m(zone: AnyZone) -> float:
    """Corridor position where the test route leaves a zone's junction (the merge point, the
    end of the reduced limit, the roundabout's east exit after half a turn, the intersection's
    entry: its junction is measured in the built network like the merge's) [m]."""
    if isinstance(zone, MergeZone | IntersectionZone):
        return zone_entry_m(zone)
    if isinstance(zone, SpeedReduction):
        return zone.start_position_m + zone.length_m
    return zone.entry_position_m + math.pi * zone.radius_m


def _check_merge_zone(m: OnRampMerge, v: Vehicles, label: str) -> None:
    # A human driver is seen once it is in the merge's control zone; a ramp CAV already
    # committed to the merging zone then relies on it braking, so it must be able to stop
    # within the zone from the main road's limit at its emergency deceleration (a
    # generated corridor with a 39.8 m zone had two collisions in two minutes at 50 %,
    # with 60 m one in ten minutes; from 75 m none on three seeds).
    needed = m.speed_limit_mps * m.speed_limit_mps / (2.0 * v.emergency_decel_mps2)
    if m.control_zone_length_m < needed - 1e-9:
        raise ValueError(
            f"{label}.control_zone_length_m = {m.control_zone_length_m:g} is shorter than "
            f"the {needed:.4g} m in which a driver at the main road's speed limit "
            f"({m.speed_limit_mps:g} m/s) stops at vehicles.emergency_decel_mps2 "
            f"({v.emergency_decel_mps2:g} m/s^2)"
        )


def _check_roundabout_zone(r: _RoundaboutGeometry, v: Vehicles, label: str) -> None:
    if r.merging_zone_length_m >= math.pi * r.radius_m / 2:
        raise ValueError(
            f"{label}.merging_zone_length_m must be shorter than a quarter of the circle"
        )
    # A CAV entering the roundabout's control zone at its speed limit must be able to
    # slow to v_min before the merging zone, as the plans' slowest trajectory does; in a
    # shorter zone CAVs that enter fast get no plan and reach the junction too fast to
    # give way (a generated corridor with 18.75 m had four collisions in two minutes).
    # Nothing slows CAVs before this zone; at the merge the main road slows to a speed
    # worked out from the zone's length and the ramp is capped likewise.
    _check_waiting_room(r, v, label, "roundabout")


def _check_side_roads(zone: AnyZone) -> None:
    """A ramp or side road is at least as long as the zone's control zone (on it, vehicles are
    controlled from where the control zone starts; a shorter road would start inside it)."""
    if isinstance(zone, MergeZone):
        lengths = [("ramp_length_m", zone.ramp_length_m)]
    elif isinstance(zone, IntersectionZone):
        lengths = [("side_length_m", zone.side_length_m)]
    else:
        return
    for key, length in lengths:
        if length < zone.control_zone_length_m:
            raise ValueError(
                f"zone '{zone.name}': its control zone ({zone.control_zone_length_m:g} m) is "
                f"longer than the road before it ({key} = {length:g} m)"
            )


def _check_waiting_room(
    r: _RoundaboutGeometry | IntersectionZone, v: Vehicles, label: str, what: str
) -> None:
    """A CAV entering the control zone at the zone's limit can slow to v_min before it."""
    needed = (r.speed_limit_mps * r.speed_limit_mps - v.v_min_mps**2) / (-2.0 * v.u_min_mps2)
    if r.control_zone_length_m < needed - 1e-9:
        raise ValueError(
            f"{label}.control_zone_length_m = {r.control_zone_length_m:g} is shorter "
            f"than the {needed:.4g} m in which a CAV entering at the {what}'s speed "
            f"limit ({r.speed_limit_mps:g} m/s) slows to vehicles.v_min_mps "
            f"({v.v_min_mps:g} m/s) at vehicles.u_min_mps2 ({v.u_min_mps2:g} m/s^2)"
        )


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


class SectionsVolumeLevel(_Frozen):
    """Hourly demand of one volume level (the three-section layout)."""

    main_vph: float = Field(gt=0, description="arrivals on the test route [veh/h]")
    adjacent_vph: float = Field(
        ge=0, description="arrivals on the adjacent roads, ramp and roundabout together [veh/h]"
    )


def _default_volumes() -> dict[str, SectionsVolumeLevel]:
    return {
        "high": SectionsVolumeLevel(main_vph=500, adjacent_vph=800),
        "medium": SectionsVolumeLevel(main_vph=400, adjacent_vph=600),
        "low": SectionsVolumeLevel(main_vph=300, adjacent_vph=400),
    }


DepartSpeed = Literal["max", "desired", "avg", "last", "speedLimit"]
DepartPos = Literal["base", "last", "free", "random_free"]


class _Departures(_Frozen):
    depart_speed: DepartSpeed = Field(
        "max",
        description="SUMO departSpeed: 'max' enters as fast as the gap ahead safely allows, "
        "as a driver joining the road would",
    )
    depart_pos: DepartPos = Field(
        "base", description="SUMO departPos on the first edge of each road"
    )


class SectionsDemand(_Departures):
    """Poisson arrivals per road and how vehicles enter the network (the three-section layout:
    the adjacent volume is split between the ramp and the roundabout's road)."""

    volumes: dict[str, SectionsVolumeLevel] = Field(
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


class VolumeLevel(_Frozen):
    """Hourly demand of the test route at one volume level (each zone's road has its own,
    e.g. ``ramp_vph``)."""

    main_vph: float = Field(gt=0, description="arrivals on the test route [veh/h]")


class Demand(_Departures):
    """The test route's Poisson arrivals per volume level and how vehicles enter the network."""

    volumes: dict[str, VolumeLevel] = Field(
        default_factory=lambda: {
            name: VolumeLevel(main_vph=level.main_vph) for name, level in _default_volumes().items()
        },
        description="volume levels by name: the test route's arrivals",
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


class _ScenarioBase(_Frozen):
    name: str = Field(min_length=1, description="short name of the scenario")
    description: str = Field("", description="what the scenario represents")
    vehicles: Vehicles = Field(default_factory=Vehicles, description="vehicle limits and models")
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
    def _whole_action_step(self) -> _ScenarioBase:
        action = self.vehicles.imperfection.action_step_s
        step = self.simulation.step_s
        if action is not None and abs(action / step - round(action / step)) > 1e-9:
            raise ValueError(
                f"vehicles.imperfection.action_step_s = {action:g} must be a whole number of "
                f"simulation steps ({step:g} s)"
            )
        return self


SECTIONS = ("merge", "speed_reduction", "roundabout")
"""The three sections of the layout before the zone sequence (and the names of its zones)."""
SECTION_ROADS = {"merge": "ramp", "roundabout": "roundabout"}
"""The road names of the three-section layout's zones (its routes and vehicle ids)."""


class Sections(_ScenarioBase):
    """The three-section layout (before issue 15): one merge, one SRZ and one roundabout, in
    this order, the adjacent volume split between the ramp and the roundabout's road. Still
    read (a file without ``zones``) and the form in which any corridor it can express is
    hashed and stored, so that runs and studies keep their identity (`Scenario.sections`)."""

    merge: OnRampMerge = Field(default_factory=OnRampMerge, description="z = 1, on-ramp merge")
    speed_reduction: SpeedReductionZone = Field(
        default_factory=SpeedReductionZone, description="z = 2, speed reduction zone"
    )
    roundabout: Roundabout = Field(default_factory=Roundabout, description="z = 3, roundabout")
    demand: SectionsDemand = Field(default_factory=SectionsDemand, description="traffic demand")

    @model_validator(mode="after")
    def _ordered_layout(self) -> Sections:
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
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)
        _check_roundabout_zone(r, self.vehicles, "roundabout")
        _check_merge_zone(m, self.vehicles, "merge")
        return self

    def to_scenario(self) -> Scenario:
        """The same corridor as a sequence of zones (the road volumes are the products the
        split gives, computed as before: adjacent x share and adjacent x (1 - share))."""
        d = self.demand
        share = d.ramp_share
        rb = self.roundabout.model_dump(exclude={"exit_length_m"})
        zones = [
            MergeZone(
                **self.merge.model_dump(),
                road=SECTION_ROADS["merge"],
                ramp_vph={k: v.adjacent_vph * share for k, v in d.volumes.items()},
                ramp_leaves_after="speed_reduction" if d.ramp_leaves_before_roundabout else None,
            ),
            SpeedReduction(**self.speed_reduction.model_dump()),
            RoundaboutZone(
                **rb,
                road=SECTION_ROADS["roundabout"],
                adjacent_vph={k: v.adjacent_vph * (1.0 - share) for k, v in d.volumes.items()},
            ),
        ]
        demand = Demand(
            volumes={k: VolumeLevel(main_vph=v.main_vph) for k, v in d.volumes.items()},
            depart_speed=d.depart_speed,
            depart_pos=d.depart_pos,
        )
        common = self.model_dump(exclude={"merge", "speed_reduction", "roundabout", "demand"})
        return Scenario(
            **common, zones=zones, exit_length_m=self.roundabout.exit_length_m, demand=demand
        )


def _default_zones() -> list:
    return list(Sections(name="defaults").to_scenario().zones)


class Scenario(_ScenarioBase):
    """One corridor (a sequence of zones along the test route) with its vehicles and demand.

    The zones are ordered by position; each has a control zone of length L_z upstream of its
    merging zone (the SRZ: of its reduced section). The test route's speed limit: the road to
    a merge, roundabout or intersection has that zone's limit (its control zone is on it), the
    road to an SRZ keeps the limit of the road before it, and the road after the last zone has
    the last merge's, roundabout's or intersection's.
    """

    zones: list[ZoneSpec] = Field(
        default_factory=_default_zones,
        min_length=1,
        description="the zones along the test route, in driving order",
    )
    exit_length_m: float = Field(
        120.0,
        gt=0,
        description="length of the test route after its last zone's junction (a merge's merge "
        "point, an SRZ's end, a roundabout's east exit, where it enters an intersection) [m]",
    )
    demand: Demand = Field(default_factory=Demand, description="traffic demand")

    @model_validator(mode="after")
    def _valid_corridor(self) -> Scenario:
        names = [z.name for z in self.zones]
        for i, name in enumerate(names):
            if name in names[:i]:
                raise ValueError(f"two zones are named '{name}': give each zone its own name")
        roads = [road for z in self.zones for road, _ in z.roads()]
        for i, road in enumerate(roads):
            if road == "main" or road in roads[:i]:
                raise ValueError(
                    f"two roads are named '{road}' ('main' is the test route's): give each "
                    "zone's road its own name"
                )
        if isinstance(self.zones[0], SpeedReduction):
            raise ValueError(
                f"zone '{self.zones[0].name}': a corridor cannot begin with a speed reduction "
                "zone (the road before it takes its limit from the zone before it)"
            )
        levels = set(self.demand.volumes)
        previous_end, previous = 0.0, None
        for zone in self.zones:
            entry = zone_entry_m(zone)
            control = entry - zone.control_zone_length_m
            if control < previous_end - 1e-9:
                where = (
                    f"the end of zone '{previous.name}' at {previous_end:g} m"
                    if previous is not None
                    else "the start of the route"
                )
                raise ValueError(
                    f"zone '{zone.name}': its control zone starts at {control:g} m, before "
                    f"{where} (zones must not overlap and are listed in driving order)"
                )
            for road, volumes in zone.roads():
                if set(volumes) != levels:
                    raise ValueError(
                        f"zone '{zone.name}': road '{road}' has volumes for "
                        f"{sorted(volumes) or 'no level'} but demand.volumes has "
                        f"{sorted(levels)}: give one per level"
                    )
                for level, vph in volumes.items():
                    if not (vph >= 0 and math.isfinite(vph)):
                        raise ValueError(
                            f"zone '{zone.name}': road '{road}' has {vph!r} veh/h at "
                            f"'{level}': volumes must be at least 0"
                        )
            _check_side_roads(zone)
            if isinstance(zone, MergeZone):
                _check_merge_zone(zone, self.vehicles, zone.name)
                later = names[names.index(zone.name) + 1 :]
                if zone.ramp_leaves_after is not None and zone.ramp_leaves_after not in later:
                    raise ValueError(
                        f"zone '{zone.name}': ramp_leaves_after = '{zone.ramp_leaves_after}' "
                        f"must name a later zone ({', '.join(later) or 'there is none'})"
                    )
                leaves = next((z for z in self.zones if z.name == zone.ramp_leaves_after), None)
                if isinstance(leaves, MergeZone | IntersectionZone):
                    # (its route would run on through the next zone's control zone, which
                    # would not know these vehicles)
                    raise ValueError(
                        f"zone '{zone.name}': ramp_leaves_after = '{leaves.name}' names "
                        f"{'a merge' if isinstance(leaves, MergeZone) else 'an intersection'}"
                        "; the ramp's vehicles may leave after a speed reduction zone or a "
                        "roundabout"
                    )
            if isinstance(zone, RoundaboutZone):
                _check_roundabout_zone(zone, self.vehicles, zone.name)
            if isinstance(zone, IntersectionZone):
                _check_waiting_room(zone, self.vehicles, zone.name, "intersection")
            if (
                isinstance(previous, MergeZone | IntersectionZone)
                and not isinstance(zone, SpeedReduction)
                and zone.speed_limit_mps != previous.speed_limit_mps
            ):
                raise ValueError(
                    f"zone '{zone.name}': its speed limit ({zone.speed_limit_mps:g} m/s) must "
                    f"equal that of zone '{previous.name}' before it "
                    f"({previous.speed_limit_mps:g} m/s): the road between them carries the "
                    "merging zone of the one and the control zone of the other (or put an SRZ "
                    "between)"
                )
            previous_end = max(entry + zone_merging_length_m(zone), zone_exit_m(zone))
            previous = zone
        if previous_end > self.test_route_length_m + 1e-9:
            raise ValueError(
                f"zone '{previous.name}': its merging zone ends at {previous_end:g} m, past the "
                f"end of the route at {self.test_route_length_m:g} m (lengthen exit_length_m)"
            )
        capping = {z.max_lateral_accel_mps2 for z in self.roundabouts if z.curvature_caps_speed}
        if len(capping) > 1:
            raise ValueError(
                "roundabouts that cap their speed by curvature must share one "
                "max_lateral_accel_mps2 (netconvert applies one turn-speed limit)"
            )
        return self

    # --- the corridor (nominal; the built network is measured in network.py) ---

    @property
    def roundabouts(self) -> list[RoundaboutZone]:
        return [z for z in self.zones if isinstance(z, RoundaboutZone)]

    def zone(self, name: str) -> AnyZone:
        """The zone of that name."""
        for zone in self.zones:
            if zone.name == name:
                return zone
        raise KeyError(name)

    @property
    def test_route_length_m(self) -> float:
        """Nominal length of the test route: its last junction's end + the exit [m]."""
        return zone_exit_m(self.zones[-1]) + self.exit_length_m

    def intervals(self) -> list[Zone]:
        """The zones as control and merging intervals of the test route (nominal), z = 1, 2, ..."""
        return [
            Zone(
                index=i + 1,
                name=z.name,
                kind=z.kind,
                control_start_m=zone_entry_m(z) - z.control_zone_length_m,
                merge_start_m=zone_entry_m(z),
                merge_end_m=zone_entry_m(z) + zone_merging_length_m(z),
                speed_limit_mps=z.speed_limit_mps,
            )
            for i, z in enumerate(self.zones)
        ]

    def road_limits_mps(self) -> list[float]:
        """The speed limit of the test route's road before each zone, and after the last one
        (the rule of the class docstring) [m/s]."""
        limits: list[float] = []
        for zone in self.zones:
            srz = isinstance(zone, SpeedReduction)
            limits.append(limits[-1] if srz else zone.speed_limit_mps)
        limits.append(
            next(
                z.speed_limit_mps for z in reversed(self.zones) if not isinstance(z, SpeedReduction)
            )
        )
        return limits

    def speed_limits(self) -> list[tuple[float, float, float]]:
        """Nominal speed limits along the test route as (start_m, end_m, limit_mps); stretches
        of equal limit are joined."""
        pieces: list[tuple[float, float, float]] = []
        position = 0.0
        road = self.road_limits_mps()
        for zone, limit in zip(self.zones, road, strict=False):
            entry, exit_ = zone_entry_m(zone), zone_exit_m(zone)
            pieces.append((position, entry, limit))
            if exit_ > entry:  # the SRZ's reduced section, the roundabout's half turn
                pieces.append((entry, exit_, zone.speed_limit_mps))
            position = exit_
        pieces.append((position, self.test_route_length_m, road[-1]))
        joined: list[tuple[float, float, float]] = []
        for start, end, limit in pieces:
            if joined and joined[-1][2] == limit:
                joined[-1] = (joined[-1][0], end, limit)
            elif end > start:
                joined.append((start, end, limit))
        return joined

    def road_rates_vph(self, volume: str) -> dict[str, float]:
        """Arrival rate of each road at a volume level, the test route ('main') first, then the
        zones' roads in corridor order (each road's index selects its random streams) [veh/h]."""
        rates = {"main": self.demand.volumes[volume].main_vph}
        for zone in self.zones:
            for road, volumes in zone.roads():
                rates[road] = volumes[volume]
        return rates

    def roads_on_route_at(self, name: str) -> list[str]:
        """The roads on the test route when it reaches zone ``name`` (arriving on its main
        approach): 'main', each merge's road after its merge until it leaves, each
        roundabout's road that leaves by the east arm onto the test route, and each side road
        that turns onto it at a T."""
        on: list[str] = ["main"]
        leaving: dict[str, str] = {}
        for zone in self.zones:
            if zone.name == name:
                return on
            if isinstance(zone, MergeZone):
                on.append(zone.road_name)
                if zone.ramp_leaves_after is not None:
                    leaving[zone.road_name] = zone.ramp_leaves_after
            elif isinstance(zone, RoundaboutZone) and zone.adjacent_exit_arm == "east":
                on.append(zone.road_name)
            elif isinstance(zone, IntersectionZone) and zone.turns:
                on.append(zone.roads()[0][0])
            on = [road for road in on if leaving.get(road) != zone.name]
        raise KeyError(name)

    # --- identity ---

    def sections(self) -> Sections | None:
        """The corridor in the three-section form, if that form expresses it exactly (one
        merge, one SRZ, one roundabout, in this order, with those names and the roads 'ramp'
        and 'roundabout', and a split of the adjacent volume that gives the road volumes bit
        for bit); None otherwise. Such a corridor keeps the hash, the stored form and the
        network ids it had before the zone sequence."""
        if [z.kind for z in self.zones] != list(SECTIONS) or [z.name for z in self.zones] != list(
            SECTIONS
        ):
            return None
        merge, srz, rb = self.zones
        if (merge.road, rb.road) != (SECTION_ROADS["merge"], SECTION_ROADS["roundabout"]):
            return None
        if merge.ramp_leaves_after not in (None, "speed_reduction"):
            return None
        levels = list(self.demand.volumes)
        ramp = [merge.ramp_vph[k] for k in levels]
        other = [rb.adjacent_vph[k] for k in levels]
        totals = [r + o for r, o in zip(ramp, other, strict=True)]
        first = next((i for i, t in enumerate(totals) if t > 0), None)
        shares = [0.5] if first is None else [ramp[first] / totals[first]]
        shares.append(round(shares[0], 12))
        for share in shares:
            adjacent = []
            for r, o, t in zip(ramp, other, totals, strict=True):
                found = next(
                    (a for a in (t, round(t, 6)) if a * share == r and a * (1.0 - share) == o),
                    None,
                )
                if found is None:
                    break
                adjacent.append(found)
            else:
                data = self.model_dump(mode="json", exclude={"zones", "exit_length_m", "demand"})
                strip = {"kind", "name", "road"}
                data["merge"] = merge.model_dump(
                    mode="json", exclude=strip | {"ramp_vph", "ramp_leaves_after"}
                )
                data["speed_reduction"] = srz.model_dump(mode="json", exclude=strip)
                data["roundabout"] = {
                    **rb.model_dump(mode="json", exclude=strip | {"adjacent_vph"}),
                    "exit_length_m": self.exit_length_m,
                }
                data["demand"] = {
                    "volumes": {
                        k: {"main_vph": self.demand.volumes[k].main_vph, "adjacent_vph": a}
                        for k, a in zip(levels, adjacent, strict=True)
                    },
                    "ramp_share": share,
                    "ramp_leaves_before_roundabout": merge.ramp_leaves_after is not None,
                    "depart_speed": self.demand.depart_speed,
                    "depart_pos": self.demand.depart_pos,
                }
                try:
                    view = Sections.model_validate(data)
                except ValidationError:
                    return None
                if view.to_scenario() == self:
                    return view
        return None

    def stored_data(self) -> dict:
        """The scenario as stored in run.json and study.json: the three-section form where it
        expresses the corridor (`sections`), else the zone sequence; `scenario_from_dict`
        reads both."""
        view = self.sections()
        return (view or self).model_dump(mode="json")

    def content_hash(self) -> str:
        """SHA-256 of the scenario's canonical JSON (`stored_data`; stable across runs and
        machines)."""
        data = self.stored_data()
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
    kind: ZoneKind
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
    if kind in ("union_tag_invalid", "union_tag_not_found"):
        found = ctx.get("tag")
        given = f"is {found!r}" if kind == "union_tag_invalid" else "is missing"
        kinds = ", ".join(f"'{k}'" for k in get_args(ZoneKind))
        return f"'{key}.kind' {given} but must be one of {kinds}"
    if kind == "value_error":
        message = str(ctx.get("error", error["msg"]))
        return message if not error["loc"] else f"'{key}': {message}"
    if kind == "string_pattern_mismatch" and ctx.get("pattern") == ZONE_NAME:
        return (
            f"'{key}' is {error.get('input')!r} but a name must start with a letter and hold "
            "only letters, digits, '_' and '-'"
        )
    if kind == "too_short" and error["loc"] == ("zones",):
        return "'zones' is empty: a corridor needs at least one zone"
    return f"'{key}' is {error.get('input')!r}: {error['msg'].lower()}"


def validate_model(
    model: type[ModelT], data: dict, source: str, error: type[Exception] = ScenarioError
) -> ModelT:
    """Validate a parsed mapping into ``model``; the error is one sentence naming source and key."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        first = dict(exc.errors()[0])
        first["loc"] = _zone_locations(data, tuple(first["loc"]))
        more = len(exc.errors()) - 1
        suffix = f" (and {more} more problem{'s' if more > 1 else ''})" if more else ""
        raise error(f"{source}: {_describe_error(first)}{suffix}.") from None


def _zone_locations(data: dict, loc: tuple) -> tuple:
    """An error's location in ``zones`` named by the zone: ``zones[<name>].<key>``."""
    if len(loc) >= 2 and loc[0] == "zones" and isinstance(loc[1], int):
        zones = data.get("zones")
        entry = zones[loc[1]] if isinstance(zones, list) and loc[1] < len(zones) else None
        name = entry.get("name") if isinstance(entry, dict) else None
        if not isinstance(name, str):
            kind = entry.get("kind") if isinstance(entry, dict) else None
            name = (
                kind
                if isinstance(kind, str)
                and not any(
                    isinstance(z, dict) and z.get("kind") == kind and z is not entry for z in zones
                )
                else f"#{loc[1] + 1}"
            )
        rest = loc[2:]
        if rest and rest[0] in get_args(ZoneKind):  # the tag of the union
            rest = rest[1:]
        return (f"zones[{name}]", *rest)
    return loc


def scenario_from_dict(data: dict, source: str) -> Scenario:
    """Validate a parsed scenario mapping, in either form: a sequence of ``zones``, or the
    three sections ``merge``, ``speed_reduction`` and ``roundabout`` (the layout before the
    zone sequence; a file with neither is that layout at its defaults). Errors name the
    source and the key."""
    if not isinstance(data, dict) or "zones" not in data:
        return validate_model(Sections, data, source).to_scenario()
    both = [key for key in SECTIONS if key in data]
    if both:
        raise ScenarioError(
            f"{source}: give the corridor either as 'zones' or as the sections merge, "
            f"speed_reduction and roundabout, not both ('{both[0]}' is there too)."
        )
    if not isinstance(data["zones"], list):
        raise ScenarioError(
            f"{source}: 'zones' must be an array of tables ([[zones]]), one per zone."
        )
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
    third item, names the setting in errors about its path.

    A path's first part may name a zone (``merge.control_zone_length_m``). A corridor the
    three-section form expresses is changed in that form when every path exists there (so
    ``demand.ramp_share`` and the stored studies' variants keep working, and their hashes)."""
    view = scenario.sections()
    data = view.model_dump(mode="json") if view is not None else None
    if data is None or not all(_has_path(data, path) for path, _, _ in items):
        data = scenario.model_dump(mode="json")
    zones = {z["name"]: z for z in data.get("zones", [])}
    for path, value, label in items:
        node = data
        for i, part in enumerate(path[:-1]):
            child = zones.get(part) if i == 0 and part not in data else node.get(part)
            if not isinstance(child, dict):
                where = ".".join(path[: i + 1])
                sections = ", ".join(
                    [k for k, v in data.items() if isinstance(v, dict)] + list(zones)
                )
                raise ScenarioError(
                    f"{label}: '{where}' is not a section or zone of the scenario "
                    f"(its sections and zones: {sections})."
                )
            node = child
        node[path[-1]] = value
    return scenario_from_dict(data, source)


def _has_path(data: dict, path: list[str]) -> bool:
    node = data
    for part in path[:-1]:
        node = node.get(part) if isinstance(node, dict) else None
    return isinstance(node, dict) and path[-1] in node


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
