"""ROS glue shared by the learner and simulator nodes: signals, spinning, typed list parameters.

Signals
-------
With the rclpy 7.1.6 wheels a node sometimes ignored the first SIGINT or SIGTERM: rclpy's
own handler is meant to wake the executor's wait, and about one time in five the wait
went on (a plain ``rclpy.spin`` script does the same).  :func:`init` therefore starts rclpy
*without* its signal handlers and installs Python ones that only set a flag;
:func:`spin_until` waits in slices of :data:`SPIN_SLICE` seconds and checks the flag
between them, so one signal stops the node within a slice plus the callback running at
that moment.  A second signal raises ``KeyboardInterrupt`` at once (for a callback that
hangs).  ``test/test_signals.py`` proves it (20 starts of each node, one SIGINT each).

Typed empty list parameters
---------------------------
rclpy infers a parameter's type from its default, and an empty list is taken for a
``BYTE_ARRAY`` (``ros2 param get`` prints ``Byte values are: []``).
:func:`declare_option` declares the parameter, and if it still holds that untyped empty
list, sets it to an empty ``STRING_ARRAY`` / ``DOUBLE_ARRAY`` before making it read-only.
"""
from __future__ import annotations

import signal
import threading

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions

#: seconds the executor waits before the stop flag is checked again
SPIN_SLICE = 0.1

#: set by the first SIGINT / SIGTERM
stop_requested = threading.Event()


def _on_signal(signum, frame):  # noqa: ARG001 - signal handler signature
    if stop_requested.is_set():
        raise KeyboardInterrupt
    stop_requested.set()


def init(args=None) -> None:
    """``rclpy.init`` without rclpy's signal handlers; SIGINT/SIGTERM set :data:`stop_requested`."""
    stop_requested.clear()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _on_signal)


def spin_until(executor, done=None) -> bool:
    """Spin ``executor`` until ``done()`` is true or a signal came; True if it was ``done``.

    Parameters
    ----------
    executor : rclpy.executors.Executor
    done : callable or None
        Checked between callbacks (``None``: spin until a signal).
    """
    while not stop_requested.is_set():
        if done is not None and done():
            return True
        executor.spin_once(timeout_sec=SPIN_SLICE)
    return False


_ARRAY_TYPES = {str: Parameter.Type.STRING_ARRAY, float: Parameter.Type.DOUBLE_ARRAY}


def declare_option(node, name: str, default, description: str, read_only: bool, item: type | None = None):
    """Declare one parameter (dynamic typing: the node's own callback checks the values).

    A list option whose value is still the empty default becomes an empty array of
    ``item``'s type (str or float) instead of rclpy's ``BYTE_ARRAY``.
    """
    desc = ParameterDescriptor(description=description, dynamic_typing=True, read_only=False)
    node.declare_parameter(name, default, desc)
    param = node.get_parameter(name)
    typed = _ARRAY_TYPES.get(item)
    if typed is not None and param.type_ == Parameter.Type.BYTE_ARRAY and len(param.value) == 0:
        node.set_parameters([Parameter(name, typed, [])])
    if read_only:
        node.set_descriptor(name, ParameterDescriptor(description=description, dynamic_typing=True,
                                                      read_only=True))


__all__ = ["SPIN_SLICE", "stop_requested", "init", "spin_until", "declare_option"]
