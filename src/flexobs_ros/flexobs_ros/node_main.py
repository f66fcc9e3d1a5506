"""The main() every flexobs node shares: the Jazzy shutdown idiom in one place.

``rclpy.init``; build the node; for the 500 Hz nodes :func:`flexobs_ros.realtime.go_realtime`
then ``node.start()`` (what tells the other nodes this one is ready); serve it until Ctrl-C,
an external shutdown or the node's own end; then ``node.stop()`` (if it has one), its final
summary line, ``destroy_node`` and ``rclpy.try_shutdown``.  Exit status: what ``serve``
returns (0 by default), 2 for a bad parameter (``invalid parameter 'NAME': ...``, the
node's fatal log line), 1 for one of the node's ``fatal`` errors.
"""
from __future__ import annotations

import sys
from collections.abc import Callable

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.logging import get_logger

from .params import ParameterError
from .realtime import go_realtime


def final_log(node, text: str) -> None:
    """Log at exit: through rclpy while the context lives, else plainly (after Ctrl-C the
    context is gone: no rosout then)."""
    if node.context.ok():
        node.get_logger().info(text)
    else:
        print(f"[INFO] [{node.get_name()}]: {text}", file=sys.stderr, flush=True)


def run_node(make: Callable, logger_name: str, *, args=None, realtime: bool = True,
             serve: Callable | None = None, summary: Callable | None = None,
             fatal: tuple = ()) -> int:
    """Run the node ``make()`` builds (see the module docstring).  ``realtime``: go_realtime
    and ``node.start()`` before serving; ``serve(node) -> int``: the node's own spin loop
    (default ``rclpy.spin``); ``summary(node) -> str``: the line logged at the end."""
    rclpy.init(args=args)
    node = None
    rc = 0
    try:
        node = make()
        if realtime:
            go_realtime(node)   # priority + frozen heap, before start() (flexobs_ros.realtime)
            node.start()
        if serve is None:
            rclpy.spin(node)
        else:
            rc = serve(node)
    except ParameterError as e:
        get_logger(logger_name).fatal(str(e))
        rc = 2
    except fatal as e:
        get_logger(logger_name).fatal(str(e))
        rc = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            stop = getattr(node, "stop", None)
            if stop is not None:
                stop()
            if summary is not None:
                final_log(node, summary(node))
            node.destroy_node()
        rclpy.try_shutdown()
    return rc
