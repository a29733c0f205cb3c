"""lc2_ros.signals with real signals: to this process (the stop flag and the restore of
the previous handlers) and to child processes (the SIGINT -> SIGTERM -> SIGKILL stop)."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time

import pytest

from lc2_ros.signals import StopFlag, stop_on_signals, stop_processes


def test_a_signal_sets_the_flag_and_the_old_handlers_come_back() -> None:
    def mine(_signum: int, _frame: object) -> None:
        raise AssertionError("the block's signal reached the previous handler")

    before = signal.signal(signal.SIGTERM, mine)
    before_int = signal.getsignal(signal.SIGINT)
    try:
        with stop_on_signals() as stop:
            assert isinstance(stop, StopFlag) and not stop.is_set() and stop.signum == 0
            os.kill(os.getpid(), signal.SIGTERM)  # handled before kill() returns here
            assert stop.is_set() and stop.signum == signal.SIGTERM
            os.kill(os.getpid(), signal.SIGINT)  # a second signal keeps the first's number
            assert stop.signum == signal.SIGTERM
        assert signal.getsignal(signal.SIGTERM) is mine
        assert signal.getsignal(signal.SIGINT) is before_int
    finally:
        signal.signal(signal.SIGTERM, before)


def test_handlers_come_back_when_the_block_raises() -> None:
    # from Python's own handler: in the whole suite an earlier library (rclpy's handlers)
    # may have left another one behind, under which SIGINT raised nothing
    ambient = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(RuntimeError, match="inside"), stop_on_signals((signal.SIGINT,)):
            assert signal.getsignal(signal.SIGINT) is not signal.default_int_handler
            raise RuntimeError("inside")
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        # and SIGINT is a KeyboardInterrupt again, as before the block
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(200):  # the handler runs in the main thread at its next check
                time.sleep(0.01)
    finally:
        if ambient is not None:  # (None: set outside Python, nothing to put back)
            signal.signal(signal.SIGINT, ambient)


#: a child that reports how it ended: SIGINT -> exit 3 (a clean stop), or ignores signals.
CHILD = """
import signal, sys, time
ignore = sys.argv[1].split(",") if len(sys.argv) > 1 and sys.argv[1] else []
for name in ignore:
    signal.signal(getattr(signal, name), signal.SIG_IGN)
if "SIGINT" not in ignore:
    signal.signal(signal.SIGINT, lambda *_: sys.exit(3))
print("ready", flush=True)
while True:
    time.sleep(0.05)
"""


def _child(ignore: str) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen([sys.executable, "-c", CHILD, ignore], stdout=subprocess.PIPE)
    assert proc.stdout is not None and proc.stdout.readline() == b"ready\n"  # handlers set
    return proc


def test_stop_processes_escalates_only_as_far_as_each_child_needs(
        caplog: pytest.LogCaptureFixture) -> None:
    procs = {"clean": _child(""), "stubborn": _child("SIGINT"),
             "deaf": _child("SIGINT,SIGTERM")}
    try:
        with caplog.at_level(logging.WARNING, logger="lc2_ros.signals"):
            status = stop_processes(procs, grace_s=2.0, term_s=2.0, kill_s=5.0)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
            assert p.stdout is not None
            p.stdout.close()
    assert status == {"clean": 3, "stubborn": -signal.SIGTERM, "deaf": -signal.SIGKILL}
    warnings = [r.getMessage() for r in caplog.records]
    assert warnings == ["stubborn, deaf outlived the stop: sending SIGTERM",
                        "deaf outlived the stop: sending SIGKILL"]


def test_stop_processes_leaves_finished_children_alone(
        caplog: pytest.LogCaptureFixture) -> None:
    done = subprocess.Popen([sys.executable, "-c", "raise SystemExit(7)"])
    done.wait()
    with caplog.at_level(logging.WARNING, logger="lc2_ros.signals"):
        assert stop_processes({"done": done}, grace_s=5.0) == {"done": 7}
    assert not caplog.records
