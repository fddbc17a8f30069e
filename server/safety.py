"""The bridge's safety layer: a pure state machine (no clocks, threads or sockets).

The bridge never trusts the network. Every call passes `now_s`, the bridge's own monotonic clock,
so the rules are testable without sleeping:

- Lease: one operator at a time. `cmd/arm` takes the lease when it is free and the operator's
  liveliness token exists; it holds while the token exists and ends on `cmd/release` or when
  the token goes. Commands from anyone else are rejected and counted (`not_leaseholder`).
- Watchdog: while `armed`, no accepted command (any kind, `cmd/heartbeat` included) from the
  leaseholder for `watchdog_s` (200 ms) → balanced stop: mode `stopping`, then `stopped` once
  the measured speed stays near zero; latched until the leaseholder sends `cmd/arm`.
- Stop: `cmd/stop` from the leaseholder: the same balanced stop at once (`deadman`), latched
  until its `cmd/arm`; the lease stays. The app sends it when the person commanding it is gone
  (server/remote.py), so the robot need not wait for the watchdog.
- E-stop: the same balanced stop, latched in `estop` until the leaseholder's `cmd/arm`. It is
  never refused: from any sender the transport let through (leaseholder or not, with or
  without a liveliness token), whatever its seq or age. Counted per sender (`estops_by`).
- Fall: the bridge reports it (`on_fall`); torques are zeroed, mode `fallen`, latched until
  `cmd/reset` (sim twin) or a bridge restart.
- I/O lost: the bridge's I/O process (Zenoh) died (`on_io_lost`): every operator is out of
  reach, as if all tokens went: balanced stop (`io_lost`), latched; token events from the next
  I/O process re-announce the operators, the leaseholder must re-arm.
- Stale commands: `seq` must increase per sender; a command whose one-way delay
  (bridge receive time − sender's `t`) exceeds the smallest delay seen from that sender by more
  than `max_delay_s` was stuck in a buffer and is rejected (`stale_time`). Clock offsets between
  machines cancel out: only the delay *variation* is judged. Each sender's record starts afresh
  with its liveliness token (a restarted operator counts from 0 again), and nobody's seq or
  delay can touch another sender's: a forged seq jump under one name blocks only that name.

`operator` everywhere is the identity the transport vouches for (the key's `<operator>` chunk,
server.protocol), never a field of the payload.

A balanced stop is `Drive(0, 0)` with the goal cleared: the controller's MPC decelerates to zero
velocity and holds while balancing (a WIP cannot just cut torque). `effective_targets` swaps the
operator's targets for it; the controller never knows.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field, replace

from controllers.interface import Drive, Goal, PoseTarget, Targets

IDLE, ARMED, STOPPING, STOPPED, ESTOP, FALLEN = (
    "idle",
    "armed",
    "stopping",
    "stopped",
    "estop",
    "fallen",
)
HALTED = (STOPPING, STOPPED, ESTOP)


@dataclass(frozen=True)
class SafetyParams:
    watchdog_s: float = 0.200
    max_delay_s: float = 0.100  # extra one-way delay beyond the best seen → stale
    stopped_speed_mps: float = 0.03
    stopped_rate_radps: float = 0.05
    stopped_hold_s: float = 0.3  # speeds must stay small this long to call it stopped


@dataclass(frozen=True)
class Decision:
    accepted: bool
    reason: str = "ok"


@dataclass
class _Lease:
    operator: str
    last_rx_s: float


@dataclass
class _Sender:
    """What freshness is judged against, per sender."""

    last_seq: int = -1
    min_delay_s: float = float("inf")


MAX_SENDERS = 256  # senders tracked for freshness; more: the oldest unleased one is forgotten


@dataclass
class SafetySupervisor:
    """Mode, lease, watchdog and reject counters. Not thread-safe: the bridge holds a lock."""

    params: SafetyParams = field(default_factory=SafetyParams)
    mode: str = IDLE
    stop_reason: str = ""
    stop_since_s: float | None = None
    rejected: Counter = field(default_factory=Counter)
    reject_count: int = 0  # sum of `rejected`: the bridge copies the counters when it changes
    accepted: int = 0
    last_rx_s: float | None = None  # bridge clock of the last accepted command
    targets: Targets = field(default_factory=Targets)
    estops_by: Counter = field(default_factory=Counter)  # accepted e-stops per sender
    estop_count: int = 0
    last_estop_by: str = ""
    _lease: _Lease | None = None
    _senders: dict[str, _Sender] = field(default_factory=dict)
    _alive: set[str] = field(default_factory=set)
    _slow_since_s: float | None = None
    _frozen_ee: dict[str, PoseTarget] = field(default_factory=dict)
    _hold: tuple | None = None  # (targets, frozen_ee, hold Targets): see effective_targets

    # --- queries ----------------------------------------------------------------------------
    @property
    def operator(self) -> str | None:
        return None if self._lease is None else self._lease.operator

    def lease_min_delay_s(self) -> float | None:
        """The smallest one-way delay seen from the leaseholder (None: no lease)."""
        return None if self._lease is None else self._sender(self._lease.operator).min_delay_s

    def last_cmd_age_s(self, now_s: float) -> float | None:
        return None if self.last_rx_s is None else now_s - self.last_rx_s

    @property
    def zero_torque(self) -> bool:
        return self.mode == FALLEN

    def effective_targets(self) -> Targets:
        """What the controller gets this tick: the operator's targets only while armed."""
        if self.mode == ARMED:
            return self.targets
        # built once per halt, not once per 1 kHz tick: the key changes only when a halt,
        # an arm or a reset swaps the targets or the frozen end-effector goals
        hold = self._hold
        if hold is None or hold[0] is not self.targets or hold[1] is not self._frozen_ee:
            ee = dict(self._frozen_ee or self.targets.ee)
            hold = self._hold = (
                self.targets,
                self._frozen_ee,
                Targets(
                    goal=None,
                    drive=Drive(0.0, 0.0),
                    ee=ee,
                    gaze_point_world_m=self.targets.gaze_point_world_m,
                ),
            )
        return hold[2]

    # --- inputs -----------------------------------------------------------------------------
    def on_liveliness(self, operator: str, alive: bool, now_s: float) -> None:
        """A token PUT or DELETE: either way the sender's seq/delay record starts afresh (a new
        token is a new session of that operator, counting from 0)."""
        self._senders.pop(operator, None)
        if alive:
            self._alive.add(operator)
            return
        self._alive.discard(operator)
        if self.operator == operator:
            self._end_lease("lease_lost", now_s)

    def on_reject(self, reason: str) -> Decision:
        """Count a rejected payload (malformed, invalid... or not armed): the one place the
        reject counters change."""
        self.rejected[reason] += 1
        self.reject_count += 1
        return Decision(False, reason)

    def on_command(
        self, kind: str, operator: str, seq: int, t_sender_s: float, now_s: float, apply=None
    ) -> Decision:
        """Judge one validated command. `apply(targets) -> Targets` updates the operator's
        targets when the command is accepted and may act (drive, goal, ee, tasks)."""
        if kind == "estop":
            return self._estop(operator, now_s)
        if self.mode == FALLEN and kind not in ("reset", "arm"):
            return self.on_reject("fallen")
        if kind == "arm":
            decision = self._arm(operator, seq, t_sender_s, now_s)
        elif self._lease is None or operator != self._lease.operator:
            decision = Decision(False, "not_leaseholder")
        else:
            decision = self._check_fresh(operator, seq, t_sender_s, now_s)
        if not decision.accepted:
            return self.on_reject(decision.reason)
        lease = self._lease
        assert lease is not None
        sender = self._sender(operator)
        sender.last_seq, lease.last_rx_s, self.last_rx_s = seq, now_s, now_s
        sender.min_delay_s = min(sender.min_delay_s, now_s - t_sender_s)
        self.accepted += 1
        return self._act(kind, now_s, apply)

    def on_io_lost(self, now_s: float) -> None:
        """The bridge's I/O process is gone: no operator can be heard or seen any more."""
        self._alive.clear()
        if self._lease is not None:
            self._end_lease("io_lost", now_s)

    def on_fall(self, now_s: float, reason: str = "fall") -> None:
        if self.mode != FALLEN:
            self.mode, self.stop_reason, self.stop_since_s = FALLEN, reason, now_s

    def on_overrun(self, now_s: float) -> None:
        """The control loop fell hopelessly behind its deadline: balanced stop (`overrun`),
        latched like the watchdog's. Idle or halted robots are already holding."""
        if self.mode == ARMED:
            self._halt(STOPPING, "overrun", now_s)

    def tick(self, now_s: float, speed_mps: float, rate_radps: float) -> str:
        """Advance the watchdog and the stopping → stopped transition; returns the mode."""
        if (
            self.mode == ARMED
            and self._lease is not None
            and (now_s - self._lease.last_rx_s > self.params.watchdog_s)
        ):
            self._halt(STOPPING, "watchdog", now_s)
        if self.mode == STOPPING:
            self._settle(now_s, speed_mps, rate_radps)
        return self.mode

    # --- internals --------------------------------------------------------------------------
    def _estop(self, operator: str, now_s: float) -> Decision:
        """Never refused (module docstring): no lease, seq, age or liveliness test. Fallen
        stays fallen (its torques are already zero)."""
        self.estops_by[operator] += 1
        self.estop_count += 1
        self.last_estop_by = operator
        self.accepted += 1
        self._halt(ESTOP, "estop", now_s)
        return Decision(True)

    def _arm(self, operator: str, seq: int, t_sender_s: float, now_s: float) -> Decision:
        if operator not in self._alive:
            return Decision(False, "no_liveliness")
        if self._lease is not None and self._lease.operator != operator:
            return Decision(False, "lease_held")
        fresh = self._check_fresh(operator, seq, t_sender_s, now_s)
        if fresh.accepted and self._lease is None:
            self._lease = _Lease(operator, now_s)
        return fresh  # a replayed arm must not re-arm

    def _sender(self, operator: str) -> _Sender:
        sender = self._senders.get(operator)
        if sender is None:
            if len(self._senders) >= MAX_SENDERS:
                self._forget_one()
            sender = self._senders[operator] = _Sender()
        return sender

    def _forget_one(self) -> None:
        leaseholder = self.operator
        for name in self._senders:
            if name != leaseholder:
                del self._senders[name]
                return

    def _check_fresh(self, operator: str, seq: int, t_sender_s: float, now_s: float) -> Decision:
        sender = self._sender(operator)
        if seq <= sender.last_seq:
            return Decision(False, "stale_seq")
        if now_s - t_sender_s - sender.min_delay_s > self.params.max_delay_s:
            return Decision(False, "stale_time")
        return Decision(True)

    def _act(self, kind: str, now_s: float, apply) -> Decision:
        if kind == "arm":
            if self.mode in (IDLE, *HALTED):
                # re-arming starts from a hold: old drive/goal targets do not resume by surprise
                self.targets = replace(self.targets, drive=Drive(0.0, 0.0), goal=None)
                self.mode, self.stop_reason, self.stop_since_s = ARMED, "", None
                self._frozen_ee = {}
            return Decision(True)
        if kind == "release":
            self._end_lease("released", now_s)
            return Decision(True)
        if kind == "reset":
            self.mode, self.stop_reason, self.stop_since_s = IDLE, "", None
            self.targets = Targets()
            self._frozen_ee = {}
            return Decision(True)
        if kind == "heartbeat":
            return Decision(True)
        if kind == "stop":
            if self.mode == ARMED:
                self._halt(STOPPING, "deadman", now_s)
            return Decision(True)
        if self.mode != ARMED:
            # the command proves the operator alive (counted above) but moves nothing
            return self.on_reject("not_armed")
        if apply is not None:
            self.targets = apply(self.targets)
        return Decision(True)

    def _end_lease(self, reason: str, now_s: float) -> None:
        if self.mode == ARMED:
            self._halt(STOPPING, reason, now_s)
        self._lease = None

    def _halt(self, mode: str, reason: str, now_s: float) -> None:
        if self.mode == FALLEN:
            return
        if self.mode not in HALTED:
            self._frozen_ee = dict(self.targets.ee)  # goals frozen where they were
        if mode == ESTOP or self.mode not in HALTED:
            self.mode, self.stop_reason, self.stop_since_s = mode, reason, now_s
            self._slow_since_s = None

    def _settle(self, now_s: float, speed_mps: float, rate_radps: float) -> None:
        slow = (
            abs(speed_mps) < self.params.stopped_speed_mps
            and abs(rate_radps) < self.params.stopped_rate_radps
        )
        if not slow:
            self._slow_since_s = None
            return
        if self._slow_since_s is None:
            self._slow_since_s = now_s
        if now_s - self._slow_since_s >= self.params.stopped_hold_s:
            self.mode = STOPPED


def apply_drive(v_mps: float, omega_radps: float):
    """`apply` for cmd/drive: drive wins over the goal (controllers.interface.Targets)."""
    return lambda targets: replace(targets, drive=Drive(v_mps, omega_radps))


def apply_goal(x_m: float, y_m: float, heading_rad: float | None):
    """`apply` for cmd/goal: the wheels follow the goal again (drive cleared)."""
    return lambda targets: replace(targets, goal=Goal(x_m, y_m, heading_rad), drive=None)
