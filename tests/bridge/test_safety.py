"""server.safety: the bridge's state machine, driven with explicit times (no sleeping)."""

from __future__ import annotations

from controllers.interface import Drive, Goal
from server.safety import (
    SafetyParams,
    SafetySupervisor,
    apply_drive,
    apply_goal,
)


class Operator:
    """Sends commands to a supervisor with increasing seq; `t` is its own clock (offset)."""

    def __init__(self, sup: SafetySupervisor, name: str = "alice", clock_offset_s: float = 1000.0):
        self.sup, self.name, self.offset, self.seq = sup, name, clock_offset_s, 0

    def send(self, kind: str, now_s: float, apply=None, delay_s: float = 0.001, seq=None):
        self.seq += 1
        return self.sup.on_command(
            kind,
            self.name,
            self.seq if seq is None else seq,
            now_s - delay_s + self.offset,
            now_s,
            apply,
        )


def armed(now_s: float = 0.0):
    sup = SafetySupervisor(SafetyParams())
    sup.on_liveliness("alice", True, now_s)
    op = Operator(sup)
    assert op.send("arm", now_s).accepted
    assert sup.mode == "armed" and sup.operator == "alice"
    return sup, op


def test_arm_needs_a_liveliness_token():
    sup = SafetySupervisor()
    assert Operator(sup).send("arm", 0.0).reason == "no_liveliness"
    assert sup.mode == "idle" and sup.rejected["no_liveliness"] == 1


def test_drive_is_applied_only_while_armed():
    sup, op = armed()
    assert op.send("drive", 0.01, apply_drive(0.4, 0.1)).accepted
    assert sup.effective_targets().drive == Drive(0.4, 0.1)
    op.send("estop", 0.02)
    assert sup.mode == "estop"
    assert op.send("drive", 0.03, apply_drive(0.5, 0.0)).reason == "not_armed"
    assert sup.effective_targets().drive == Drive(0.0, 0.0)
    assert sup.effective_targets().goal is None


def test_watchdog_stops_after_200ms_of_silence_and_latches():
    sup, op = armed()
    op.send("drive", 0.0, apply_drive(0.4, 0.0))
    assert sup.tick(0.199, 0.4, 0.0) == "armed"
    assert sup.tick(0.2011, 0.4, 0.0) == "stopping"
    assert sup.stop_reason == "watchdog" and sup.stop_since_s == 0.2011
    assert sup.effective_targets().drive == Drive(0.0, 0.0)
    # decelerating: stays stopping until slow for stopped_hold_s
    assert sup.tick(0.3, 0.2, 0.0) == "stopping"
    assert sup.tick(0.4, 0.001, 0.0) == "stopping"
    assert sup.tick(0.71, 0.001, 0.0) == "stopped"
    # later commands prove the operator alive but do not move the robot
    assert op.send("drive", 1.0, apply_drive(0.4, 0.0)).reason == "not_armed"
    assert sup.tick(5.0, 0.0, 0.0) == "stopped"
    # re-arm: starts from a hold, not from the stale drive
    assert op.send("arm", 5.1).accepted and sup.mode == "armed"
    assert sup.effective_targets().drive == Drive(0.0, 0.0)


def test_heartbeat_feeds_the_watchdog():
    sup, op = armed()
    for i in range(1, 20):
        op.send("heartbeat", 0.1 * i)
        assert sup.tick(0.1 * i + 0.15, 0.0, 0.0) == "armed"


def test_lease_lost_when_the_token_goes():
    sup, op = armed()
    op.send("drive", 0.01, apply_drive(0.3, 0.0))
    sup.on_liveliness("alice", False, 0.05)
    assert sup.mode == "stopping" and sup.stop_reason == "lease_lost"
    assert sup.operator is None


def test_second_operator_is_rejected_and_counted():
    sup, _ = armed()
    sup.on_liveliness("mallory", True, 0.0)
    mallory = Operator(sup, "mallory")
    assert mallory.send("arm", 0.01).reason == "lease_held"
    assert mallory.send("drive", 0.02, apply_drive(1.0, 0.0)).reason == "not_leaseholder"
    assert sup.mode == "armed" and sup.operator == "alice"
    assert sup.rejected == {"lease_held": 1, "not_leaseholder": 1}


def test_anyones_estop_stops_whatever_its_seq_or_age():
    """Stopping is always possible: no lease, seq, age or liveliness test for cmd/estop."""
    sup, alice = armed()
    alice.send("drive", 0.01, apply_drive(0.6, 0.0))
    stranger = Operator(sup, "stranger")  # no liveliness token, no lease
    assert stranger.send("estop", 0.02, seq=0, delay_s=30.0).accepted
    assert sup.mode == "estop" and sup.operator == "alice"
    assert sup.effective_targets().drive == Drive(0.0, 0.0)
    # the leaseholder's own e-stop after a forged seq jump and 300 ms late: accepted too
    assert alice.send("estop", 0.03, seq=0, delay_s=0.3).accepted
    assert sup.estops_by == {"stranger": 1, "alice": 1} and not sup.rejected
    # only the leaseholder re-arms; the stranger cannot
    assert stranger.send("arm", 0.04).reason == "no_liveliness"
    assert alice.send("arm", 0.05).accepted and sup.mode == "armed"


def test_estop_while_fallen_keeps_zero_torque():
    sup, op = armed()
    sup.on_fall(0.5)
    assert op.send("estop", 0.6).accepted
    assert sup.mode == "fallen" and sup.zero_torque


def test_seq_and_delay_are_judged_per_sender():
    """A seq jump or a huge delay under one name never blocks another name."""
    sup, alice = armed()
    sup.on_liveliness("mallory", True, 0.0)
    mallory = Operator(sup, "mallory")
    assert mallory.send("heartbeat", 0.01, seq=10**12).reason == "not_leaseholder"
    assert mallory.send("arm", 0.02, seq=10**12).reason == "lease_held"
    assert alice.send("drive", 0.03, apply_drive(0.2, 0.0)).accepted
    assert sup.effective_targets().drive == Drive(0.2, 0.0)


def test_a_new_token_restarts_the_senders_seq():
    sup, op = armed()
    op.send("heartbeat", 0.01, seq=500)
    sup.on_liveliness("alice", False, 0.02)  # the app restarts: token gone, lease lost
    sup.on_liveliness("alice", True, 0.03)
    assert Operator(sup).send("arm", 0.04).accepted  # seq 1 again
    assert sup.operator == "alice"


def test_stop_halts_balanced_at_once_and_keeps_the_lease():
    """The app's stop when its operator is gone: no watchdog wait, the lease stays its own."""
    sup, op = armed()
    assert op.send("drive", 0.01, apply_drive(0.2, 0.0)).accepted
    assert op.send("stop", 0.02).accepted
    assert sup.mode == "stopping" and sup.stop_reason == "deadman" and sup.operator == "alice"
    assert sup.effective_targets().drive == Drive(0.0, 0.0)
    assert op.send("drive", 0.03, apply_drive(0.2, 0.0)).reason == "not_armed"  # latched
    assert op.send("arm", 0.04).accepted and sup.mode == "armed"
    sup.on_liveliness("bob", True, 0.05)
    assert Operator(sup, "bob").send("stop", 0.06).reason == "not_leaseholder"
    assert sup.mode == "armed"


def test_release_frees_the_lease_for_another_operator():
    sup, op = armed()
    op.send("release", 0.01)
    assert sup.operator is None and sup.mode == "stopping"
    sup.on_liveliness("bob", True, 0.02)
    assert Operator(sup, "bob").send("arm", 0.03).accepted
    assert sup.mode == "armed" and sup.operator == "bob"


def test_stale_seq_and_delayed_commands_are_never_applied():
    sup, op = armed()
    assert op.send("drive", 0.010, apply_drive(0.2, 0.0)).accepted
    # replayed / reordered sequence number
    assert op.send("drive", 0.011, apply_drive(0.9, 0.0), seq=1).reason == "stale_seq"
    # sent 150 ms ago by the operator's clock: stuck in a buffer beyond max_delay (100 ms)
    assert op.send("drive", 0.2, apply_drive(0.9, 0.0), delay_s=0.151).reason == "stale_time"
    # a delay within the allowance is fine, whatever the clock offset
    assert op.send("drive", 0.21, apply_drive(0.3, 0.0), delay_s=0.05).accepted
    assert sup.effective_targets().drive == Drive(0.3, 0.0)
    assert sup.rejected == {"stale_seq": 1, "stale_time": 1}


def test_replayed_arm_does_not_rearm():
    sup, op = armed()
    sup.tick(1.0, 0.0, 0.0)  # watchdog
    assert sup.mode == "stopping"
    assert op.send("arm", 1.1, seq=1).reason == "stale_seq"
    assert sup.mode == "stopping"


def test_estop_freezes_goals_and_latches():
    sup, op = armed()
    op.send("goal", 0.01, apply_goal(5.0, 0.0, None))
    assert sup.effective_targets().goal == Goal(5.0, 0.0, None)
    op.send("estop", 0.02)
    assert sup.effective_targets().goal is None
    assert sup.effective_targets().drive == Drive(0.0, 0.0)
    assert sup.tick(10.0, 0.0, 0.0) == "estop"  # latched, the watchdog does not change it
    op.send("arm", 10.1)
    assert sup.mode == "armed" and sup.effective_targets().goal is None


def test_fall_zeroes_torque_until_reset():
    sup, op = armed()
    sup.on_fall(0.5)
    assert sup.mode == "fallen" and sup.zero_torque
    assert op.send("drive", 0.6, apply_drive(0.3, 0.0)).reason == "fallen"
    assert op.send("arm", 0.7).accepted and sup.mode == "fallen"
    assert op.send("reset", 0.8).accepted
    assert sup.mode == "idle" and not sup.zero_torque
