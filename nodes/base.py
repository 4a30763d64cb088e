"""What every precontrol node needs, so that role nodes stay short.

- `PrecontrolNode(name, ConfigType)`: declares one ROS parameter per field of a config dataclass, with the
  field's default, so `--ros-args -p field:=value` and remapping work; `self.config` holds the values.
- `self.subscribe(...)`: a subscription whose callback is guarded: a message that makes it raise is logged,
  counted in `self.malformed_messages[topic]`, and dropped, and the node keeps running.
- `self.node_status`: the node's status on /diagnostics once a second (nodes.diagnostics.NodeStatus: its
  malformed counts, or what its Diagnostics or its state add; ERROR once it fails).
- `run_node(factory)`: the process main(): init, spin until SIGINT/SIGTERM, clean shutdown (bounded in time),
  exit code: 0 for a node that finished its work, 128 + the signal for a stopped one, 1 for an internal failure,
  2 for a `-p` override of a parameter the node does not declare.
"""

import dataclasses
import faulthandler
import gc
import os
import signal
import struct
import sys
import threading
import traceback
import typing
from collections import Counter
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, Generic, TypeVar

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import Executor, ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message

from learner.heap import retain_freed_memory
from nodes.diagnostics import NodeStatus

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

Config = TypeVar("Config", bound="DataclassInstance")
SCALAR_TYPES = (bool, int, float, str)


def _coerce(name: str, value: Any, field_type: Any) -> Any:
    """A parameter value as the config field's type; ValueError naming the parameter when it does not fit."""
    origin = typing.get_origin(field_type)
    if origin in (list, tuple):
        (item_type, *_) = typing.get_args(field_type) or (str,)
        if not isinstance(value, Sequence) or isinstance(value, str):
            raise ValueError(f"parameter {name!r} must be a list of {item_type.__name__}, got {value!r}")
        return origin(_coerce(name, item, item_type) for item in value)
    if field_type is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)  # `-p rate:=10` parses as an integer
    if field_type not in SCALAR_TYPES or type(value) is not field_type:
        raise ValueError(f"parameter {name!r} must be {getattr(field_type, '__name__', field_type)}, got {value!r}")
    return value


def declare_config(node: Node, config_type: type[Config]) -> Config:
    """Declare a ROS parameter per dataclass field (default: the field's default) and read them back."""
    hints = typing.get_type_hints(config_type)
    values = {}
    for field in dataclasses.fields(config_type):
        if field.default is not dataclasses.MISSING:
            default = field.default
        elif field.default_factory is not dataclasses.MISSING:
            default = field.default_factory()
        else:
            raise TypeError(f"{config_type.__name__}.{field.name} needs a default to become a parameter")
        if isinstance(default, tuple):
            default = list(default)
        # Dynamic typing lets `_coerce` accept an integer for a float field instead of rclpy refusing it.
        parameter = node.declare_parameter(field.name, default, ParameterDescriptor(dynamic_typing=True))
        values[field.name] = _coerce(field.name, parameter.value, hints[field.name])
    return config_type(**values)


class PrecontrolNode(Node, Generic[Config]):
    """A node with a typed config from ROS parameters and guarded subscriptions; subclass it as
    `PrecontrolNode[MyConfig]` so that `self.config` has MyConfig's type."""

    def __init__(self, name: str, config_type: type[Config], **node_kwargs):
        super().__init__(name, **node_kwargs)
        self.config: Config = declare_config(self, config_type)
        self.malformed_messages: Counter[str] = Counter()
        self.failure: str | None = None
        """What failed inside the node (fail()), or None."""
        self.finished_work = False
        """Whether the node ended because its work is done (finish_work()): the one way to exit 0."""
        self.node_status = NodeStatus(self)
        """Its DiagnosticStatus on /diagnostics (nodes.diagnostics)."""

    def count_malformed(self, what: str, error: Exception) -> None:
        """Log (throttled) and count one message on `what` that could not be used."""
        self.malformed_messages[what] += 1
        self.get_logger().warning(
            f"dropped malformed message on {what} ({self.malformed_messages[what]} so far): "
            f"{type(error).__name__}: {error}",
            throttle_duration_sec=1.0,
        )

    def guarded(self, callback: Callable[[Any], None], what: str) -> Callable[[Any], None]:
        """`callback`, except that an exception it raises is logged and counted under `what`, not raised: for
        callbacks that only check and store their input (the policy node's)."""

        def guarded_callback(msg):
            try:
                callback(msg)
            except Exception as error:  # one bad message must not take the node down
                self.count_malformed(what, error)

        return guarded_callback

    def subscribe(
        self,
        msg_type,
        topic: str,
        callback: Callable[[Any], None],
        qos: QoSProfile,
        raw: bool = False,
        parse: Callable[[Any], Any] | None = None,
    ):
        """A guarded subscription; raw=True: callback gets the message's serialised bytes.

        With `parse`, bad input and internal failure are told apart: parse(msg) reads and checks the message,
        and whatever it raises counts the message as malformed; callback(parse(msg)) then does the node's work,
        and what it raises is an internal failure that ends the node with a non-zero exit (run_node), so that
        its supervisor restarts it. Such a subscription takes the serialised bytes and decodes them itself
        (parse gets the bytes where raw=True), so that bytes that do not decode count as malformed too: rclpy
        drops them without a word. Without `parse`, anything the callback raises counts as malformed."""
        what = self.resolve_topic_name(topic)
        if parse is None:
            return self.create_subscription(msg_type, topic, self.guarded(callback, what), qos, raw=raw)

        def parse_then_handle(data: bytes):
            try:
                value = parse(data if raw else deserialize_message(data, msg_type))
            except Exception as error:  # bad input: counted, and the node goes on
                self.count_malformed(what, error)
                return
            callback(value)

        return self.create_subscription(msg_type, topic, parse_then_handle, qos, raw=True)

    def finish_work(self) -> None:
        """End the node because its work is done: run_node then exits 0, which a supervisor takes as done."""
        self.finished_work = True
        rclpy.try_shutdown(context=self.context)

    def fail(self, error: BaseException, during: str) -> None:
        """An internal failure outside the executor's callbacks (a worker thread): log it with its traceback and
        end the node; run_node then exits with INTERNAL_FAILURE_EXIT."""
        self.failure = f"{during}: {type(error).__name__}: {error}"
        trace = "".join(traceback.format_exception(error))
        self.get_logger().fatal(f"internal failure {self.failure}\n{trace}")
        try:
            self.node_status.update()  # the failure as ERROR on /diagnostics, once, before the node ends
        except Exception as publish_error:  # the node ends either way; the log has the failure
            self.get_logger().warning(f"could not report the failure on /diagnostics: {publish_error}")
        rclpy.try_shutdown(context=self.context)


CPU_DMA_LATENCY = "/dev/cpu_dma_latency"
"""Linux's PM QoS file for the CPUs' wake-up latency (kernel docs: power/pm_qos_interface)."""


def hold_cpu_wakeup_latency(microseconds: int) -> int:
    """Ask the kernel to keep every CPU's wake-up latency at most `microseconds` (0: no idle state deeper than
    polling) for as long as the returned file descriptor stays open; closing it, or the process ending in any
    way, ends the request. What cyclictest and real-time control set-ups do: a CPU that sleeps between camera
    frames wakes slowly and cold. Raises OSError where the file is missing or not writable (it needs root, or a
    udev rule granting write access)."""
    fd = os.open(CPU_DMA_LATENCY, os.O_WRONLY)
    try:
        os.write(fd, struct.pack("i", microseconds))
    except OSError:
        os.close(fd)
        raise
    return fd


CLEAN_UP_DEADLINE_S = 4.0
"""How long a node may take to end after SIGINT or SIGTERM, or after its spin loop ends by itself: its own files
and workers, then ROS's teardown of its entities and context. Fast DDS's teardown can block for good (a CI run
saw a node wait for SIGKILL after a peer's kill -9); this is under the supervisor's stop_timeout_s (5 s), so that
such a node still stops on SIGINT instead of waiting for the escalation."""
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def stopped_exit_code(stop_signal: int | None) -> int:
    """The exit code of a node that ends: 128 + the signal that stopped it (the shell's convention, so that a
    supervisor that did not send it sees a node that did not finish), 0 without one."""
    return 128 + stop_signal if stop_signal is not None else 0


class CleanUpDeadline:
    """Ends the process `seconds` after arm() unless cancel() comes first, writing every thread's stack and a
    line to stderr, with exit code stopped_exit_code(the stop signal).

    arm() is called by run_node when the spin loop ends, and by a daemon thread on the first SIGINT or SIGTERM;
    the first call counts. The thread is woken through signal.set_wakeup_fd, which CPython's C signal handler
    writes to (rclpy's handlers chain to it) even while the main thread is stuck in C code. Main thread only."""

    def __init__(self, seconds: float):
        self.seconds = seconds
        self._timer = threading.Timer(seconds, self._give_up)
        self._timer.daemon = True
        self._armed = threading.Lock()
        self.stop_signal: int | None = None
        """The first SIGINT or SIGTERM the process got, or None."""
        self.signalled = threading.Event()
        # A Python-level SIGTERM handler puts CPython's C handler (and so the wake-up write) behind rclpy's.
        self._sigterm_handler = signal.getsignal(signal.SIGTERM)
        if self._sigterm_handler == signal.SIG_DFL:
            signal.signal(signal.SIGTERM, lambda signum, frame: None)
        # `node &` in a script without job control starts the process with SIGINT ignored, and CPython then
        # installs no handler of its own: rclpy's would still stop the node, but unseen here, so it would exit 0
        # (finished) instead of 130 (stopped). SIGINT stops a node however it was started.
        if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
            signal.signal(signal.SIGINT, signal.default_int_handler)
        read_fd, self._write_fd = os.pipe()
        os.set_blocking(self._write_fd, False)
        self._wakeup_fd = signal.set_wakeup_fd(self._write_fd)
        threading.Thread(target=self._arm_on_signal, args=(read_fd,), daemon=True).start()

    def _arm_on_signal(self, read_fd: int) -> None:
        with os.fdopen(read_fd, "rb", buffering=0) as wakeups:
            while signals := wakeups.read(16):  # empty at cancel(): the write end is closed
                stops = [signum for signum in signals if signum in STOP_SIGNALS]
                if stops:
                    if self.stop_signal is None:
                        self.stop_signal = stops[0]
                        self.signalled.set()
                    self.arm()

    def arm(self) -> None:
        if self._armed.acquire(blocking=False):
            self._timer.start()

    def cancel(self) -> None:
        self._timer.cancel()
        signal.set_wakeup_fd(self._wakeup_fd)
        if self._sigterm_handler == signal.SIG_DFL:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
        os.close(self._write_fd)

    def _give_up(self) -> None:
        faulthandler.dump_traceback(all_threads=True)
        print(
            f"[precontrol] the node did not end within {self.seconds:g} s of its stop (stacks above); "
            "exiting without the rest of its clean-up",
            file=sys.stderr,
            flush=True,
        )
        os._exit(stopped_exit_code(self.stop_signal))


UNKNOWN_PARAMETER_EXIT = 2
"""run_node's exit code when the command line sets a parameter the node does not declare."""
INTERNAL_FAILURE_EXIT = 1
"""run_node's exit code after an internal failure (PrecontrolNode.fail, or an exception out of a callback)."""


def undeclared_parameter_overrides(node: Node) -> list[str]:
    """Parameters given to `node` (`-p name:=value`, a params file) that it did not declare. rclpy ignores them
    without a word, so a misspelt parameter would silently leave its default in place; run_node refuses them.
    Reads rclpy's private `_parameter_overrides`, the one place the node's command-line parameters are kept."""
    return sorted(name for name in node._parameter_overrides if not node.has_parameter(name))


def run_node(
    node_factory: Callable[[], Node],
    args: list[str] | None = None,
    executor_type: Callable[[], Executor] = EventsExecutor,
) -> int:
    """Init rclpy, build the node, freeze what start-up made out of the garbage collector's sight (gc.freeze),
    spin until SIGINT/SIGTERM or rclpy shutdown (a node that is done calls
    rclpy.try_shutdown()), clean up; ends within CLEAN_UP_DEADLINE_S of a stop signal or of the loop's end
    wherever it hangs (CleanUpDeadline); returns the exit code: 0 when the node finished its work
    (PrecontrolNode.finish_work), 128 + the signal when SIGINT or SIGTERM stopped it (so that a supervisor that
    did not send it restarts the node rather than take it as done), UNKNOWN_PARAMETER_EXIT where the command
    line sets a parameter the node does not declare (the message names it and the declared ones), or
    INTERNAL_FAILURE_EXIT after an internal failure: an exception out of a callback (with PrecontrolNode.subscribe's
    `parse`, one that is not about the message) or a call of node.fail().
    Usage: `sys.exit(run_node(MyNode))`.

    EventsExecutor receives several times faster than the default executor, but in this rclpy it cannot call
    two-argument (message info) callbacks: such nodes pass executor_type=SingleThreadedExecutor. Its spin()
    ignores signals, so the loop spins once at a time and checks rclpy.ok(), which the signal handlers clear.
    """
    retain_freed_memory()
    deadline = CleanUpDeadline(CLEAN_UP_DEADLINE_S)  # before rclpy.init, whose signal handlers chain to it
    node = None
    try:
        rclpy.init(args=sys.argv if args is None else args)
        node = node_factory()
        undeclared = undeclared_parameter_overrides(node)
        if undeclared:
            declared = sorted(node.list_parameters([], 0).names)
            print(
                f"[precontrol] {node.get_fully_qualified_name()}: unknown parameter(s) {undeclared} "
                f"(a typo?); it declares {declared}",
                file=sys.stderr,
                flush=True,
            )
            return UNKNOWN_PARAMETER_EXIT
        # What start-up made (modules, the model, rclpy's objects: 300K for the policy node) leaves the cyclic
        # collector's generations: a full collection over it stalls the node for far longer than a camera
        # period, a frozen one does not (bench/policy_latency.py: docs/results/node-overheads.md).
        gc.freeze()
        executor = executor_type()
        executor.add_node(node)
        while rclpy.ok():
            try:
                executor.spin_once(timeout_sec=0.1)
            except Exception as error:
                if not rclpy.ok():
                    # A callback that was running when the signal came finds its publishers' context shut down:
                    # a race with the shutdown, not a failure of the node.
                    break
                if isinstance(node, PrecontrolNode):
                    node.fail(error, "in a callback")
                else:
                    raise
        if getattr(node, "failure", None):
            return INTERNAL_FAILURE_EXIT
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        deadline.arm()
        try:
            if node is not None:
                node.destroy_node()
            rclpy.try_shutdown()
        finally:
            deadline.cancel()
    if getattr(node, "finished_work", False):
        return 0
    # The loop ended without the node's own finish: a stop signal, which the deadline's thread may not have read yet.
    deadline.signalled.wait(0.5)
    return stopped_exit_code(deadline.stop_signal)
