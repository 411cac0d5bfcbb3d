"""What every node executable does around its node: split the command line, spin, shut down cleanly."""

from __future__ import annotations

import ctypes
import gc
import os
import signal
import sys
from collections.abc import Callable, Sequence

import rclpy
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.experimental.events_executor import EventsExecutor
from rclpy.node import Node
from rclpy.signals import uninstall_signal_handlers

LAUNCHER_PID_ENV = "TARGET_PROTECTION_LAUNCHER_PID"
"""Environment variable a launcher (:class:`~target_protection.ros.swarm.Children`) sets to its pid."""
_PR_SET_PDEATHSIG = 1


def die_with_launcher() -> None:
    """In a node process started by a launcher (:data:`LAUNCHER_PID_ENV` set): get SIGTERM when the launcher
    dies (Linux prctl PR_SET_PDEATHSIG), or exit now if it already has. Called by the node itself, after exec:
    a ``preexec_fn`` would run Python between fork and exec in a launcher whose DDS threads may hold locks."""
    launcher = os.environ.get(LAUNCHER_PID_ENV)
    if launcher is None:
        return
    ctypes.CDLL(None).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != int(launcher):  # it died before the prctl: no signal will come
        sys.exit(1)


def split_ros_args(argv: Sequence[str] | None) -> tuple[list[str], list[str]]:
    """(own arguments, ``--ros-args …`` tail) of ``argv`` (default: ``sys.argv[1:]``)."""
    args = list(sys.argv[1:] if argv is None else argv)
    ros_args = args[args.index("--ros-args"):] if "--ros-args" in args else []
    return args[: len(args) - len(ros_args)], ros_args


def spin_and_shut_down(node: Node, spin: Callable[[Executor], None], finish: Callable[[], None] | None = None,
                       *, events: bool = False) -> None:
    """Spin ``node`` in its own executor until ``spin`` returns, Ctrl-C or an external shutdown; then
    run ``finish`` (if given) and release the node, the executor and the default context.

    ``events``: rclpy's C++ ``EventsExecutor`` (experimental in Jazzy) instead of the Python
    ``SingleThreadedExecutor``, for nodes that handle every topic of the run (the emulator): measured
    here, it cuts the per-message cost enough that the Defenders' ticks stay on time on two cores."""
    executor: Executor = EventsExecutor() if events else SingleThreadedExecutor()
    try:  # from here a Ctrl-C, even before the spin, shuts down cleanly
        executor.add_node(node)
        # Everything built so far (modules, node, brain) lives until the end: keep it out of the garbage
        # collector's full passes, which would otherwise stall a control tick now and then.
        gc.freeze()
        spin(executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        # The shutdown is under way: rclpy's handlers would only ask for it again, so a launcher's SIGTERM (sent
        # when SIGINT has not ended the process within its grace period), or a second Ctrl-C, would be swallowed
        # by a stalled DDS teardown until SIGKILL. From here either ends the process at once.
        uninstall_signal_handlers()  # type: ignore[no-untyped-call]
        signal.signal(signal.SIGINT, signal.SIG_DFL)  # not Python's KeyboardInterrupt, a traceback mid-teardown
        if finish is not None:
            finish()
        executor.shutdown()
        node.destroy_node()  # type: ignore[no-untyped-call]
        rclpy.try_shutdown()  # type: ignore[attr-defined]
