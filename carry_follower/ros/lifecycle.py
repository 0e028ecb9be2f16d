"""Driving a managed (lifecycle) node over its ``lifecycle_msgs`` services,
as ``ros2 lifecycle set`` does (ros2cli is not in the PyPI wheels)."""

from __future__ import annotations

import time

from lifecycle_msgs.srv import ChangeState, GetState

#: Transition labels a client may ask for.
TRANSITIONS = ("configure", "cleanup", "activate", "deactivate", "shutdown")


class LifecycleError(RuntimeError):
    pass


class LifecycleClient:
    """Service clients for the node ``target`` (its fully qualified name,
    e.g. ``/follower_controller``), created on ``node``; every call spins
    with ``spin()`` until the answer is in or ``timeout_s`` passed."""

    def __init__(self, node, target: str, spin):
        target = target if target.startswith("/") else "/" + target
        self.target = target
        self.spin = spin
        self._change = node.create_client(ChangeState,
                                          f"{target}/change_state")
        self._get = node.create_client(GetState, f"{target}/get_state")

    def ready(self) -> bool:
        return (self._change.service_is_ready()
                and self._get.service_is_ready())

    def _call(self, client, req, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        while not client.service_is_ready():
            if time.monotonic() > deadline:
                raise LifecycleError(f"{client.srv_name}: service not "
                                     f"available within {timeout_s:g} s")
            self.spin()
        fut = client.call_async(req)
        while not fut.done():
            if time.monotonic() > deadline:
                raise LifecycleError(f"{client.srv_name}: no answer within "
                                     f"{timeout_s:g} s")
            self.spin()
        return fut.result()

    def change(self, label: str, timeout_s: float = 10.0) -> bool:
        """Ask for the transition ``label``; True when the node made it
        (False: refused or failed; the node logs why)."""
        req = ChangeState.Request()
        # By label: the node resolves it in its current state (shutdown
        # is one label for three transitions).
        req.transition.label = label
        return bool(self._call(self._change, req, timeout_s).success)

    def state(self, timeout_s: float = 10.0) -> tuple[int, str]:
        """``(id, label)`` of the node's current state."""
        s = self._call(self._get, GetState.Request(), timeout_s).current_state
        return int(s.id), str(s.label)
