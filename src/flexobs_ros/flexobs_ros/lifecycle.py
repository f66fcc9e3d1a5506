"""What every flexobs node class does when its constructor fails.

A ``Node.__init__`` that raises after ``super().__init__`` (a bad parameter, a mechanism file
that does not load) leaves an rcl node with publishers and services behind, referenced by
nothing.  Python's garbage collector then finalises it at an arbitrary later moment, on
whatever thread happens to allocate — seen here in a test run: inside a YAML parse of the next
test, after the first node's context had been shut down, where Fast DDS 2.14's teardown of the
orphaned writers (intraprocess delivery of their removal to a reader of the same participant)
waited for its event thread for ever: the whole suite hung.  :func:`destroy_on_failure` makes
the failure path deterministic: the half-built node is destroyed before the exception leaves
the constructor.
"""
from __future__ import annotations

import contextlib
import functools


def destroy_on_failure(init):
    """Decorate a Node subclass's ``__init__``: if it raises, ``destroy_node()`` the instance
    (what super().__init__ created: its rcl node, publishers, services) and re-raise."""
    @functools.wraps(init)
    def wrapper(self, *args, **kwargs):
        try:
            init(self, *args, **kwargs)
        except BaseException:
            # super().__init__ itself may have failed: nothing to destroy then
            with contextlib.suppress(Exception):
                self.destroy_node()
            raise
    return wrapper
