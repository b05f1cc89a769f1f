"""The one arming rule: who lets the car move, and when it must wait for a person again."""

from __future__ import annotations

import threading

from runtime.arming import Arming


def steps(arming: Arming, count: int, **kwargs) -> list[bool]:
    values = {"valid_step": True, "stop_reason": "", "deadman_held": None, "fault": "", **kwargs}
    return [arming.update(**values) for _ in range(count)]


def request_during_steps(arming: Arming, **kwargs) -> tuple[bool, str]:
    """A person's arm request from another thread, answered by the loop's next steps."""
    answer = {}
    thread = threading.Thread(target=lambda: answer.update(result=arming.request("a person")))
    thread.start()
    while thread.is_alive():
        steps(arming, 1, **kwargs)
        thread.join(0.005)
    return tuple(answer["result"][:2])


def test_without_a_person_the_car_arms_itself_once_warm():
    arming = Arming(require_person=False, warmup_steps=3)
    assert steps(arming, 5) == [False, False, False, True, True]
    assert arming.status == "armed by itself (safety.require_arm = false)"


def test_a_person_arms_and_every_stop_then_needs_the_person_again():
    arming = Arming(require_person=True, warmup_steps=2)
    assert steps(arming, 10) == [False] * 10  # nobody asked
    assert "edge-run arm" in arming.status
    assert request_during_steps(arming) == (True, "armed by a person")
    assert steps(arming, 3) == [True] * 3
    assert not arming.update(True, "watchdog: no command for 100 ms", None, "")
    assert steps(arming, 10) == [False] * 10  # no re-arming by itself after the fault
    assert arming.status.startswith("disarmed: watchdog: no command for 100 ms")
    assert request_during_steps(arming) == (True, "armed by a person")


def test_a_request_while_warming_up_or_faulted_is_refused_with_the_reason():
    arming = Arming(require_person=True, warmup_steps=50)
    accepted, message = request_during_steps(arming)
    assert not accepted and "warming up" in message
    steps(arming, 60)
    fault = "VESC fault: over temperature (FET)"
    assert request_during_steps(arming, fault=fault) == (False, f"not armed: {fault}")


def test_a_request_to_a_frozen_loop_times_out_and_is_not_kept():
    arming = Arming(require_person=True, warmup_steps=0)
    assert arming.request("a person", timeout_s=0.05)[:2] == (
        False,
        "not armed: the loop did not answer within 0.05 s",
    )
    assert steps(arming, 3) == [False] * 3  # the late loop does not arm on the stale request


def test_a_persons_stop_latches_even_without_require_arm():
    arming = Arming(require_person=False, warmup_steps=1)
    assert steps(arming, 3)[-1]
    arming.person_stopped("STOP from the control channel")
    assert not arming.armed and arming.status.startswith("disarmed: STOP from the control channel")
    assert steps(arming, 10, stop_reason="") == [False] * 10
    assert request_during_steps(arming)[0]


def test_the_deadman_arms_only_when_pressed_after_the_start_and_after_every_stop():
    arming = Arming(require_person=True, warmup_steps=2, deadman=True)
    assert steps(arming, 5, deadman_held=True) == [False] * 5  # held since before the start
    assert "release the dead-man button and press it again" in arming.status
    assert steps(arming, 1, deadman_held=False) == [False]
    assert steps(arming, 2, deadman_held=True) == [True, True]
    assert steps(arming, 1, deadman_held=False) == [False]  # let go: stopped at once
    assert arming.status.startswith("disarmed: dead-man button released")
    assert steps(arming, 1, deadman_held=True) == [True]
    assert not arming.update(True, "camera stalled", True, "")  # held through a stall
    assert steps(arming, 5, deadman_held=True) == [False] * 5
    assert steps(arming, 1, deadman_held=False) + steps(arming, 3, deadman_held=True) == [False] + [True] * 3


def test_a_deadman_of_unknown_state_disarms_and_does_not_count_as_released():
    arming = Arming(require_person=True, warmup_steps=0, deadman=True)
    steps(arming, 1, deadman_held=False)
    assert steps(arming, 1, deadman_held=True) == [True]
    assert not arming.update(True, "the gamepad has been silent for 180 ms", None, "")
    assert steps(arming, 3, deadman_held=None) == [False] * 3  # silent: neither held nor released
    assert steps(arming, 3, deadman_held=True) == [False] * 3  # back, still held: release first


def test_the_control_channel_cannot_arm_a_car_armed_by_its_deadman():
    arming = Arming(require_person=True, warmup_steps=0, deadman=True)
    refused = (False, "not armed: this car arms by its gamepad's dead-man button")
    assert arming.request("a person")[:2] == refused


def test_a_stop_starts_the_warm_up_again():
    """After a stop the model's state is fresh again: it must warm up before the car moves."""
    arming = Arming(require_person=False, warmup_steps=3)
    assert steps(arming, 5)[-1]
    assert not arming.update(True, "camera stalled", None, "")
    assert steps(arming, 4) == [False, False, True, True]  # the stop's step counted as none


def test_a_fault_while_armed_disarms():
    arming = Arming(require_person=True, warmup_steps=0)
    steps(arming, 2)
    assert request_during_steps(arming)[0] and steps(arming, 1) == [True]
    assert steps(arming, 1, fault="VESC fault: over voltage") == [False]
    assert arming.status.startswith("disarmed: VESC fault: over voltage")


class Clock:
    def __init__(self):
        self.now_s = 100.0

    def __call__(self) -> float:
        return self.now_s


def leased(lease_ms: float = 500.0) -> tuple[Arming, Clock]:
    clock = Clock()
    return Arming(require_person=True, warmup_steps=0, lease_ms=lease_ms, clock=clock), clock


def arm_on_a_lease(arming: Arming) -> str:
    answer = {}
    thread = threading.Thread(target=lambda: answer.update(result=arming.request("the dashboard")))
    thread.start()
    while thread.is_alive():
        steps(arming, 1)
        thread.join(0.005)
    accepted, _, lease = answer["result"]
    assert accepted and lease
    return lease


def test_an_arm_lasts_only_while_its_lease_is_renewed():
    arming, clock = leased(500)
    lease = arm_on_a_lease(arming)
    for _ in range(10):  # renewed every 100 ms: armed for a whole second
        clock.now_s += 0.1
        assert arming.renew(lease) and steps(arming, 1) == [True]
    clock.now_s += 0.499
    assert steps(arming, 1) == [True]
    clock.now_s += 0.002  # 501 ms of silence
    assert steps(arming, 1) == [False]
    assert "the ARM from the dashboard lapsed: no renewal for 501 ms" in arming.status
    assert not arming.renew(lease)  # a lapsed lease is not taken up again
    clock.now_s += 0.1
    assert steps(arming, 5) == [False] * 5


def test_a_lease_ends_with_its_holder_and_no_other_client_renews_or_takes_it():
    arming, clock = leased(500)
    lease = arm_on_a_lease(arming)
    assert not arming.renew("a guess") and not arming.renew("")
    answer = request_during_steps(arming)
    assert answer == (False, "not armed by you: the dashboard holds the ARM")
    arming.release("a guess", "someone else hung up")
    assert steps(arming, 1) == [True]
    arming.release(lease, "edge-run arm ended (its connection closed)")
    assert steps(arming, 1) == [False] and "edge-run arm ended" in arming.status


def test_a_request_answered_as_its_wait_ends_reports_what_the_loop_did(monkeypatch):
    """The loop takes the request just as the requester's wait times out: the requester must
    say armed (it is), not "the loop did not answer"."""
    arming = Arming(require_person=True, warmup_steps=0)
    answered = threading.Event()
    original = threading.Event.wait

    def late_wait(event, timeout=None):
        if event is not answered and not answered.is_set():
            answered.set()
            steps(arming, 1)  # the loop arms while the wait is timing out
            return False
        return original(event, timeout)

    monkeypatch.setattr(threading.Event, "wait", late_wait)
    accepted, message, _ = arming.request("a person", timeout_s=0.05)
    monkeypatch.undo()
    assert arming.armed and accepted and message == "armed by a person"
