"""Drive managed (lifecycle) nodes from a driver process, without ros2cli: the lifecycle_msgs services.

``change_state(probe, "estimator", "configure")`` calls ``/estimator/change_state`` with the transition
label (configure, activate, deactivate, cleanup, shutdown; rcl resolves a label from the node's current
state, so ``shutdown`` works from any primary state) and returns whether the node made the transition;
``get_state`` reads ``/<node>/get_state``; :func:`bring_up` is what a lifecycle manager does at start-up
(configure every node in order, then activate every node in order, stopping at the first failure),
:func:`deactivate_all` its pause (deactivate in reverse order).
``probe`` is a :class:`~cert_mppi_ros.rostools.probe.Probe` (anything with ``.node`` and ``.spin_until``):
it is spun while waiting, so its subscriptions keep collecting. rclpy and lifecycle_msgs are imported
when a function runs, not with this module; the node side is :mod:`cert_mppi_ros.ros.managed`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from cert_mppi_ros.core.errors import CertMppiError
from cert_mppi_ros.ros.params import ParamSpec

AUTOSTART = ParamSpec(
    "autostart",
    True,
    "configure and activate right after start-up; false: wait in 'unconfigured' for a lifecycle manager "
    "(<node>/change_state)",
)

TRANSITIONS = ("configure", "activate", "deactivate", "cleanup", "shutdown")


class LifecycleError(CertMppiError):
    """A lifecycle service was not there or did not answer in time, or a transition failed (bring_up)."""


def service_name(node_name: str, service: str) -> str:
    """``/<node>/<service>`` (a service or topic of the node); ``node_name`` may carry a namespace."""
    return f"{node_name.rstrip('/')}/{service}" if node_name.startswith("/") else f"/{node_name}/{service}"


RESEND_AFTER = 5.0  # [s] an idempotent request unanswered this long is sent again


def call_service(
    probe: Any, srv_type: Any, name: str, request: Any, timeout: float, idempotent: bool = False
) -> Any:
    """Call service ``name`` from ``probe`` and return the response, spinning the probe meanwhile; raises
    :class:`LifecycleError` when it is not available or does not answer within ``timeout`` seconds.

    With ``idempotent`` a request unanswered for :data:`RESEND_AFTER` seconds is sent again: a service
    can be "ready" (its request reader matched) before the server has matched this client's response
    reader, and DDS then drops the response (seen with Fast DDS under load)."""
    import time

    end = time.monotonic() + timeout
    client = probe.node.create_client(srv_type, name)
    try:
        if not probe.spin_until(client.service_is_ready, timeout):
            raise LifecycleError(f"service {name} is not available (waited {timeout:g} s)")
        while True:
            left = end - time.monotonic()
            future = client.call_async(request)
            wait = min(left, RESEND_AFTER) if idempotent else left
            if probe.spin_until(future.done, max(0.0, wait)):
                return future.result()
            client.remove_pending_request(future)
            if time.monotonic() >= end:
                raise LifecycleError(f"service {name} did not answer within {timeout:g} s")
    finally:
        probe.node.destroy_client(client)


def change_state(probe: Any, node_name: str, transition: str, timeout: float = 30.0) -> bool:
    """Ask ``node_name`` for ``transition`` (one of :data:`TRANSITIONS`); True when it succeeded.

    False when the node refused it (not available from its current state) or its hook failed (e.g. a
    configure that cannot load the model: the node is back in ``unconfigured`` and says why on
    ``/diagnostics``). Raises :class:`LifecycleError` when the service is missing or does not answer
    within ``timeout`` seconds (a configure that builds or compiles takes as long as that does).
    """
    if transition not in TRANSITIONS:
        raise LifecycleError(f"transition {transition!r} is not one of {TRANSITIONS}")
    from lifecycle_msgs.srv import ChangeState

    request = ChangeState.Request()
    request.transition.label = transition
    response = call_service(probe, ChangeState, service_name(node_name, "change_state"), request, timeout)
    return bool(response.success)


def get_state(probe: Any, node_name: str, timeout: float = 10.0) -> str:
    """The label of ``node_name``'s current state (unconfigured, inactive, active, finalized, ...)."""
    from lifecycle_msgs.srv import GetState

    response = call_service(
        probe, GetState, service_name(node_name, "get_state"), GetState.Request(), timeout, idempotent=True
    )
    return str(response.current_state.label)


def bring_up(probe: Any, node_names: Sequence[str], timeout: float = 120.0) -> None:
    """Configure every node in order, then activate every node in order (a lifecycle manager's start-up).

    Raises :class:`LifecycleError` naming the first node whose transition failed or timed out (each
    transition may take ``timeout`` seconds); the nodes configured before it are left as they are.
    """
    for transition in ("configure", "activate"):
        for name in node_names:
            if not change_state(probe, name, transition, timeout):
                try:
                    state = get_state(probe, name, min(timeout, 5.0))
                except LifecycleError:
                    state = "unknown"
                raise LifecycleError(f"{transition} of {name} failed (now {state}; its /diagnostics say why)")


def deactivate_all(probe: Any, node_names: Sequence[str], timeout: float = 10.0) -> dict[str, bool]:
    """Deactivate the active nodes among ``node_names`` in reverse order; {node: deactivated}. The nodes
    stop publishing (a controller publishes its stop) but stay up, as a lifecycle manager's pause does."""
    out = {}
    for name in reversed(list(node_names)):
        try:
            out[name] = get_state(probe, name, timeout) == "active" and change_state(
                probe, name, "deactivate", timeout
            )
        except LifecycleError:
            out[name] = False
    return out
