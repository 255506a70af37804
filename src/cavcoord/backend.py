"""The one door between the run loop and SUMO: libsumo in-process (the default) or TraCI.

The loop (`cavcoord.simulation.simulate`) starts a backend, steps it, and uses only what is
here: the vehicles that departed and arrived in the step, the vehicles in the network, their
odometers and speeds in bulk, a few per-vehicle reads and commands, the vehicle type's maximum
speed and the collisions. The control layer never sees a backend.

- `LibsumoBackend`: SUMO inside this process. Its per-vehicle entry points are libsumo's SWIG
  functions themselves (`_per_step_calls`), so the hot loop costs what it did before the
  adapter. libsumo runs one simulation per process (`one_per_process`).
- `TraciBackend`: a ``sumo`` or ``sumo-gui`` process driven over TraCI's socket. Bulk reads and
  the step's departed/arrived/colliding vehicles come from subscriptions (one message per step
  instead of one per vehicle); the other calls are TraCI commands. ``connection`` gives the GUI
  code its view and drawing commands.

Both give the same run, table for table, on the same seed (`tests/test_backend.py`).
"""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np

from cavcoord.errors import UserError
from cavcoord.network import sumo_binary


class BackendError(UserError):
    """SUMO could not be started or stopped running; the message is one sentence."""


class Backend(Protocol):
    """What the run loop needs from SUMO (the attributes are plain callables that the loop
    binds once, so that a backend may hand out its fastest entry points)."""

    name: str
    one_per_process: bool  # at most one simulation per process (libsumo)
    # the exceptions that mean SUMO went away mid-run (e.g. sumo-gui's window was closed)
    disconnected: tuple[type[BaseException], ...]
    get_speed: Callable[[str], float]  # [m/s]
    get_acceleration: Callable[[str], float]  # [m/s^2]
    get_lane_position: Callable[[str], float]  # [m]
    get_leader: Callable[[str, float], tuple[str, float] | None]  # (id, gap without minGap)
    set_speed: Callable[[str, float], None]  # [m/s]; -1 hands back to the car-following model
    set_speed_mode: Callable[[str, int], None]
    set_decel: Callable[[str, float], None]  # [m/s^2]
    set_max_speed: Callable[[str, float], None]  # [m/s]
    step: Callable[[], object]  # one simulation step

    def start(self, arguments: Sequence[str]) -> None:
        """Start SUMO with these options (everything after the binary's name)."""

    def departed(self) -> tuple[str, ...]:
        """The vehicles inserted in the last step."""

    def arrived(self) -> tuple[str, ...]:
        """The vehicles that left the network in the last step."""

    def vehicle_ids(self) -> tuple[str, ...]:
        """The vehicles in the network, in SUMO's order."""

    def read(self, ids: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """Odometer [m] and speed [m/s] of these vehicles (all in the network)."""

    def type_max_speed(self, type_id: str) -> float:
        """The maximum speed of a vehicle type [m/s]."""

    def collisions(self) -> Sequence:
        """SUMO's collision records of the last step (collider, victim, type, lane, pos)."""

    def stopped(self) -> BackendError:
        """The error to raise when one of ``disconnected`` ended the run."""

    def close(self) -> None:
        """Stop SUMO; its output files are complete afterwards."""


def _per_step_calls(libsumo):
    """The libsumo calls made per vehicle or per step: speed, acceleration, odometer, leader,
    set speed, and the step itself.

    libsumo's public functions are thin Python wrappers around the SWIG entry points; calling
    those directly saves a Python frame per call (a third of the read cost). The step's
    wrapper also runs TraCI step listeners, which a run never registers.
    """
    raw = getattr(libsumo, "_libsumo", None)
    names = (
        "vehicle_getSpeed",
        "vehicle_getAcceleration",
        "vehicle_getDistance",
        "vehicle_getLeader",
        "vehicle_setSpeed",
        "simulation_step",
    )
    if raw is not None and all(hasattr(raw, n) for n in names):
        return tuple(getattr(raw, n) for n in names)
    v = libsumo.vehicle
    step = libsumo.simulationStep
    return v.getSpeed, v.getAcceleration, v.getDistance, v.getLeader, v.setSpeed, step


def _bind_vehicle_calls(backend, vehicle) -> None:
    """The per-vehicle calls that libsumo's and TraCI's vehicle domains share by name and
    that no faster entry point replaces."""
    backend.get_lane_position = vehicle.getLanePosition
    backend.set_speed_mode = vehicle.setSpeedMode
    backend.set_decel = vehicle.setDecel
    backend.set_max_speed = vehicle.setMaxSpeed
    backend.vehicle_ids = vehicle.getIDList


class LibsumoBackend:
    """SUMO in this process through libsumo (no GUI; one simulation per process)."""

    name = "libsumo"
    one_per_process = True
    disconnected = ()  # SUMO lives in this process

    def __init__(self) -> None:
        import libsumo

        self._libsumo = libsumo
        vehicle, simulation = libsumo.vehicle, libsumo.simulation
        (
            self.get_speed,
            self.get_acceleration,
            self._get_distance,
            self.get_leader,
            self.set_speed,
            self.step,
        ) = _per_step_calls(libsumo)
        _bind_vehicle_calls(self, vehicle)
        self.departed = simulation.getDepartedIDList
        self.arrived = simulation.getArrivedIDList
        self.type_max_speed = libsumo.vehicletype.getMaxSpeed
        self._colliding = simulation.getCollidingVehiclesNumber
        self._collisions = simulation.getCollisions

    def start(self, arguments: Sequence[str]) -> None:
        try:
            self._libsumo.start([sumo_binary(), *arguments])
        except self._libsumo.TraCIException as exc:
            # the scenario passed validation but SUMO cannot start with it (e.g. an emission
            # class it does not know): one sentence, like every input error; SUMO's own
            # messages, if any, are above it on stderr
            raise BackendError(f"SUMO could not start the run: {str(exc).rstrip('.')}.") from None

    def read(self, ids: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        count = len(ids)
        odometer = np.fromiter(map(self._get_distance, ids), dtype=np.float64, count=count)
        speed = np.fromiter(map(self.get_speed, ids), dtype=np.float64, count=count)
        return odometer, speed

    def collisions(self) -> Sequence:
        return self._collisions() if self._colliding() else ()

    def stopped(self) -> BackendError:
        return BackendError("libsumo stopped before the run ended.")

    def close(self) -> None:
        self._libsumo.close()


CONNECT_ATTEMPTS = 400  # ... every CONNECT_WAIT_S: SUMO has 20 s to open its port
CONNECT_WAIT_S = 0.05


class TraciBackend:
    """A ``sumo`` (or, with ``gui``, ``sumo-gui``) process driven over TraCI's socket.

    ``gui_options`` are extra options for sumo-gui only (settings file, --start, ...). The
    process is started here with ``--remote-port`` and connected with a short retry wait
    (``traci.start`` sleeps about a second first).
    """

    name = "traci"
    one_per_process = False
    disconnected = ()  # set at start (TraCI's exceptions)

    def __init__(self, gui: bool = False, gui_options: Sequence[str] = ()) -> None:
        self.gui = gui
        self.gui_options = tuple(gui_options)
        self.connection = None
        self._process: subprocess.Popen | None = None
        self._departed: tuple[str, ...] = ()
        self._arrived: tuple[str, ...] = ()
        self._colliding = 0

    def start(self, arguments: Sequence[str]) -> None:
        import traci
        import traci.constants as tc
        from sumolib.miscutils import getFreeSocketPort

        port = getFreeSocketPort()
        command = [sumo_binary(gui=self.gui), *arguments, *self.gui_options]
        command += ["--remote-port", str(port)]
        try:
            self._process = subprocess.Popen(command, stdout=subprocess.DEVNULL)
        except OSError as exc:
            raise BackendError(f"SUMO could not be started ({command[0]}): {exc}.") from None
        self.connection = self._connect(traci, port)
        self.disconnected = (traci.exceptions.FatalTraCIError, ConnectionError)
        self._variables = (tc.VAR_DISTANCE, tc.VAR_SPEED)
        c = self.connection
        vehicle, simulation = c.vehicle, c.simulation
        self._subscribe = vehicle.subscribe
        self._results = vehicle.getAllSubscriptionResults
        self._step = c.simulationStep
        self._simulation_results = simulation.getSubscriptionResults
        self._ids = (
            tc.VAR_DEPARTED_VEHICLES_IDS,
            tc.VAR_ARRIVED_VEHICLES_IDS,
            tc.VAR_COLLIDING_VEHICLES_NUMBER,
        )
        simulation.subscribe(self._ids)
        self.get_speed = vehicle.getSpeed
        self.get_acceleration = vehicle.getAcceleration
        self.get_leader = vehicle.getLeader
        self.set_speed = vehicle.setSpeed
        _bind_vehicle_calls(self, vehicle)
        self.type_max_speed = c.vehicletype.getMaxSpeed
        self._get_collisions = simulation.getCollisions

    def _connect(self, traci, port: int):
        for _ in range(CONNECT_ATTEMPTS):
            if self._process.poll() is not None:
                raise BackendError(
                    f"SUMO could not start the run: {self._binary_name()} exited with code "
                    f"{self._process.returncode} (its messages are above)."
                )
            try:
                return traci.connect(port, numRetries=0, proc=self._process)
            except (traci.exceptions.TraCIException, traci.exceptions.FatalTraCIError, OSError):
                time.sleep(CONNECT_WAIT_S)
        self._process.kill()
        raise BackendError(f"SUMO did not open its TraCI port {port} within 20 s.")

    def _binary_name(self) -> str:
        return "sumo-gui" if self.gui else "sumo"

    def stopped(self) -> BackendError:
        """The error for a SUMO that went away mid-run."""
        why = " (was its window closed?)" if self.gui else ""
        return BackendError(f"{self._binary_name()} stopped before the run ended{why}.")

    def step(self) -> None:
        self._step()
        results = self._simulation_results()
        departed_var, arrived_var, colliding_var = self._ids
        self._departed = results[departed_var]
        self._arrived = results[arrived_var]
        self._colliding = results[colliding_var]
        subscribe, variables = self._subscribe, self._variables
        for vid in self._departed:  # the answer already holds this step's values
            subscribe(vid, variables)

    def departed(self) -> tuple[str, ...]:
        return self._departed

    def arrived(self) -> tuple[str, ...]:
        return self._arrived

    def read(self, ids: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        results = self._results()
        distance_var, speed_var = self._variables
        count = len(ids)
        odometer = np.fromiter((results[v][distance_var] for v in ids), np.float64, count)
        speed = np.fromiter((results[v][speed_var] for v in ids), np.float64, count)
        return odometer, speed

    def collisions(self) -> Sequence:
        return self._get_collisions() if self._colliding else ()

    def close(self) -> None:
        if self.connection is not None:
            try:
                self.connection.close()  # waits for SUMO to write its outputs and exit
            except Exception:
                if self._process is not None and self._process.poll() is None:
                    self._process.kill()
            self.connection = None
        if self._process is not None and self._process.poll() is None:
            self._process.wait(timeout=30)
