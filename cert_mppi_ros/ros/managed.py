"""Managed (lifecycle) nodes: :class:`ManagedNode`, an ``rclpy.lifecycle.LifecycleNode`` with guarded hooks.

The standard ROS 2 state machine (unconfigured -> inactive -> active, and back) and its services
``<node>/change_state``, ``<node>/get_state``, ``<node>/get_available_states``,
``<node>/get_available_transitions`` (lifecycle_msgs) plus the ``<node>/transition_event`` topic come from
rclpy. A subclass does not override rclpy's ``on_configure(state)`` & co.; it implements the plain hooks
below, which the base class calls with every exception caught (a failed transition never kills the node):

``configure()``
    Load the model files and build (and compile) everything the loop needs, so nothing is loaded or
    compiled inside the loop. Raise (any exception; :class:`~cert_mppi_ros.core.errors.CertMppiError`
    for an expected one, e.g. a missing model file) to fail: the transition returns FAILURE, the node is
    back in ``unconfigured``, its reason is ``lifecycle_error`` (ERROR in the ``<node>: runtime`` status)
    and a later ``configure`` retries. The hook should report its own ERROR on ``/diagnostics`` too.
``activate()``
    Start the loop: create its timers, and its subscriptions where the graph should show that the node
    is ready (a lockstep plant waits for its subscribers, so a controller that compiles in configure
    subscribes here); a node that must stay visible in the graph in every state subscribes in
    ``__init__`` and ignores its inputs unless :attr:`ManagedNode.is_active` (the estimator and the
    monitor: their graph is unchanged from the unmanaged nodes). Publishers made with
    ``create_lifecycle_publisher`` are enabled by the base class after this hook returns (and disabled
    while the node is not active: their ``publish`` is a no-op), so the hook need not call ``super()``.
    Raising fails the transition (the node stays ``inactive``); the base class then runs ``deactivate()``
    to undo what the hook had created, so ``deactivate()`` must tolerate a half-done activation.
``deactivate()``
    Stop the loop: destroy the timers and subscriptions made by ``activate()``. Lifecycle
    publishers are still enabled during the hook (the controller publishes its one stop command here) and
    disabled right after. A deactivation always completes: if the hook raises, the error is reported and
    the node is ``inactive`` all the same (a node asked to stop must stop publishing).
``cleanup()``
    Release what ``configure()`` built (back to ``unconfigured``). Raising fails (stays ``inactive``).
``shutdown()``
    Last words before ``finalized``. From ``active`` the base class runs ``deactivate()`` first, so a
    node that is shut down while active (SIGINT, a manager's ``shutdown``) also publishes its stop.
    Always completes.
``lifecycle_changed(state)``
    Called after every transition with the new state label, and with "unconfigured" at start-up when
    ``autostart`` is false: report the state in the node's own ``/diagnostics`` status (e.g. "inactive";
    a node need not publish a status before this). Never called with a transition state, nor for the
    passage through "inactive" during autostart (so the first status is the outcome: active, or the
    error of a failed configure).

``autostart`` (parameter, :data:`~cert_mppi_ros.ros.lifecycle.AUTOSTART`, default true): the runtime
(:func:`~cert_mppi_ros.ros.runtime.run_node`) calls :meth:`ManagedNode.start_lifecycle` right after
construction, which configures and then activates the node, so a bare ``ros2 run`` works as an unmanaged
node did (no callback runs before: the executor spins only afterwards, so inputs that arrive during a
long configure wait in their queues); with ``autostart:=false`` the node waits in ``unconfigured`` for a lifecycle manager (the
demo, Nav2's ``lifecycle_manager``, ``ros2 lifecycle set``). On exit the runtime calls
:meth:`ManagedNode.finish_lifecycle`, the ``shutdown`` transition from whatever state the node is in.
Parameters stay declared in ``__init__`` (their descriptors, ``--help``), as do ``/diagnostics``
reporters: a node that is not active still reports why.
"""

from __future__ import annotations

import traceback
from collections.abc import Callable
from typing import Any

from rclpy.lifecycle import LifecycleNode, LifecycleNodeMixin, LifecycleState, TransitionCallbackReturn

# the state each transition ends in, on success and on failure (rcl's default state machine)
_GOAL = {
    "configure": ("inactive", "unconfigured"),
    "activate": ("active", "inactive"),
    "deactivate": ("inactive", "inactive"),
    "cleanup": ("unconfigured", "inactive"),
    "shutdown": ("finalized", "finalized"),
}


class ManagedNode(LifecycleNode):
    """A lifecycle node whose transitions run the guarded hooks of the module docstring."""

    def __init__(self, node_name: str, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self._lifecycle_state = "unconfigured"
        self.lifecycle_error = ""  # why the last transition failed; "" after a successful one
        self._lifecycle_listeners: list[Callable[[], None]] = []
        self._autostarting = False
        # rclpy raises out of the change_state service for a transition id the current state does not
        # have (a request by label is answered "false"); answer "false" to that too, never raise
        service = getattr(self, "_service_change_state", None)
        if service is not None:
            service.callback = self._guarded_change_state(service.callback)

    # -- hooks for subclasses -----------------------------------------------------------------------
    def configure(self) -> None:
        """Load and build (raise to fail); see the module docstring."""

    def activate(self) -> None:
        """Create subscriptions and timers (raise to fail)."""

    def deactivate(self) -> None:
        """Destroy what :meth:`activate` created; publish a last message (e.g. a stop)."""

    def cleanup(self) -> None:
        """Release what :meth:`configure` built (raise to fail)."""

    def shutdown(self) -> None:
        """Last words before ``finalized``."""

    def lifecycle_changed(self, state: str) -> None:
        """The node entered ``state``: report it on ``/diagnostics``."""

    # -- state -----------------------------------------------------------------------------------
    @property
    def lifecycle_state(self) -> str:
        """The primary state: unconfigured, inactive, active or finalized."""
        return self._lifecycle_state

    @property
    def is_active(self) -> bool:
        return self._lifecycle_state == "active"

    def add_lifecycle_listener(self, callback: Callable[[], None]) -> None:
        """Call ``callback()`` after every transition (the runtime republishes its status)."""
        self._lifecycle_listeners.append(callback)

    def start_lifecycle(self) -> bool:
        """With ``autostart`` (default true): configure, then activate. True when the node is active."""
        autostart = self.get_parameter("autostart").value if self.has_parameter("autostart") else True
        if not autostart:
            self.get_logger().info("autostart is false: unconfigured, waiting for a lifecycle manager")
            self._entered("unconfigured", "")
            return False
        # the passage through "inactive" is not reported: the first status is the outcome, as before
        self._autostarting = True
        try:
            if self.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                return False
            return self.trigger_activate() == TransitionCallbackReturn.SUCCESS
        finally:
            self._autostarting = False

    def finish_lifecycle(self) -> None:
        """The ``shutdown`` transition from any primary state (the runtime calls it before exiting)."""
        if self._lifecycle_state == "finalized":
            return
        try:
            self.trigger_shutdown()
        except Exception as exc:  # e.g. rcl refuses the transition: exit anyway
            self.get_logger().error(f"shutdown transition failed: {type(exc).__name__}: {exc}")

    # -- rclpy's transition callbacks (do not override in subclasses) ----------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        return self._transition("configure", self.configure, state)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        return self._transition("activate", self.activate, state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        return self._transition("deactivate", self.deactivate, state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        return self._transition("cleanup", self.cleanup, state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        if state.label == "active":
            self._call("deactivate", self.deactivate)
        return self._transition("shutdown", self.shutdown, state)

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        # reached only if something outside the guarded hooks raised; rcl goes to unconfigured
        self.get_logger().error(f"lifecycle error processing from {state.label}: back to unconfigured")
        self._call("deactivate", self.deactivate)
        self._call("cleanup", self.cleanup)
        self._entities("on_deactivate", state)
        self._entered("unconfigured", self.lifecycle_error or f"error processing from {state.label}")
        return TransitionCallbackReturn.SUCCESS

    # -- machinery -----------------------------------------------------------------------------------
    def _guarded_change_state(self, answer: Callable[[Any, Any], Any]) -> Callable[[Any, Any], Any]:
        def change_state(request: Any, response: Any) -> Any:
            try:
                return answer(request, response)
            except Exception as exc:
                self.get_logger().warning(
                    f"refused transition id {request.transition.id} {request.transition.label!r} from "
                    f"{self._lifecycle_state}: {str(exc).splitlines()[0]}"
                )
                response.success = False
                return response

        return change_state

    def _transition(
        self, name: str, hook: Callable[[], None], state: LifecycleState
    ) -> TransitionCallbackReturn:
        error = self._call(name, hook)
        if error and name == "activate":
            self._call("deactivate", self.deactivate)  # undo a half-done activation
        if error and name in ("deactivate", "shutdown"):
            self.get_logger().warning(f"{name} completes despite the error: the node stops publishing")
        ok = not error or name in ("deactivate", "shutdown")
        # lifecycle publishers: enabled after a successful activate, disabled after anything else
        self._entities("on_activate" if name == "activate" and ok else "on_deactivate", state)
        self._entered(_GOAL[name][0 if ok else 1], error)
        return TransitionCallbackReturn.SUCCESS if ok else TransitionCallbackReturn.FAILURE

    def _call(self, name: str, hook: Callable[[], None]) -> str:
        """Run ``hook``; '' or the reason it raised (logged)."""
        try:
            hook()
        except Exception as exc:
            where = traceback.extract_tb(exc.__traceback__)[-1:] if exc.__traceback__ else []
            at = f" at {where[0].filename.rsplit('/', 1)[-1]}:{where[0].lineno}" if where else ""
            reason = f"{name} failed: {type(exc).__name__}: {str(exc)[:300]}"
            self.get_logger().error(reason + at)
            return reason
        return ""

    def _entities(self, method: str, state: LifecycleState) -> None:
        """rclpy's default ``method`` (it enables or disables every lifecycle publisher)."""
        try:
            getattr(LifecycleNodeMixin, method)(self, state)
        except Exception as exc:  # a managed entity must not block the transition
            self.get_logger().error(
                f"{method} of the lifecycle publishers raised {type(exc).__name__}: {exc}"
            )

    def _entered(self, state: str, error: str) -> None:
        self._lifecycle_state = state
        self.lifecycle_error = error
        self.get_logger().info(f"lifecycle: {state}" + (f" ({error})" if error else ""))
        if self._autostarting and state == "inactive" and not error:
            return  # on the way to active
        try:
            self.lifecycle_changed(state)
        except Exception as exc:
            self.get_logger().error(f"lifecycle_changed raised {type(exc).__name__}: {exc}")
        self._notify()

    def _notify(self) -> None:
        for callback in self._lifecycle_listeners:
            try:
                callback()
            except Exception as exc:
                self.get_logger().error(f"lifecycle listener raised {type(exc).__name__}: {exc}")
