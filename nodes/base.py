"""What every precontrol node needs, so that role nodes stay short.

- `PrecontrolNode(name, ConfigType)`: declares one ROS parameter per field of a config dataclass, with the
  field's default, so `--ros-args -p field:=value` and remapping work; `self.config` holds the values.
- `self.subscribe(...)`: a subscription whose callback is guarded: a message that makes it raise is logged,
  counted in `self.malformed_messages[topic]`, and dropped, and the node keeps running.
- `run_node(factory)`: the process main(): init, spin until SIGINT/SIGTERM, clean shutdown (bounded in time),
  exit code.
"""
import ctypes
import ctypes.util
import dataclasses
import faulthandler
import gc
import os
import signal
import struct
import sys
import threading
import typing
from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import Executor, ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile

Config = TypeVar("Config")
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
        raise ValueError(f"parameter {name!r} must be {getattr(field_type, '__name__', field_type)}, "
                         f"got {value!r}")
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


class PrecontrolNode(Node):
    """A node with a typed config from ROS parameters and guarded subscriptions."""

    def __init__(self, name: str, config_type: type[Config], **node_kwargs):
        super().__init__(name, **node_kwargs)
        self.config: Config = declare_config(self, config_type)
        self.malformed_messages: Counter[str] = Counter()

    def guarded(self, callback: Callable[[Any], None], what: str) -> Callable[[Any], None]:
        """`callback`, except that an exception it raises is logged and counted under `what`, not raised."""
        def guarded_callback(msg):
            try:
                callback(msg)
            except Exception as error:  # one bad message must not take the node down
                self.malformed_messages[what] += 1
                self.get_logger().warning(
                    f"dropped malformed message on {what} ({self.malformed_messages[what]} so far): "
                    f"{type(error).__name__}: {error}", throttle_duration_sec=1.0)
        return guarded_callback

    def subscribe(self, msg_type, topic: str, callback: Callable[[Any], None], qos: QoSProfile, raw: bool = False):
        """A guarded subscription; raw=True: callback gets the message's serialised bytes."""
        return self.create_subscription(msg_type, topic, self.guarded(callback, self.resolve_topic_name(topic)),
                                        qos, raw=raw)


M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters
KEPT_FREE_BYTES = 256 * 2**20
"""Freed heap memory a node keeps for reuse instead of giving it back to the system."""
LARGEST_HEAP_BLOCK = 64 * 2**20
"""Blocks up to this size come from the heap, not from a fresh mmap each."""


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


def keep_freed_memory() -> None:
    """Let freed memory be reused by the next message instead of returned to the system. By default glibc maps
    each block over 128 KB (a 640x480 image message is 0.9 MB) afresh and unmaps it when freed: the next image's
    page faults cost 1.7 ms (415 faults) on this machine when messages are 33 ms apart, against 0.2 ms back to
    back. A no-op where the C library is not glibc."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"))
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return
    mallopt(M_TRIM_THRESHOLD, KEPT_FREE_BYTES)
    mallopt(M_MMAP_THRESHOLD, LARGEST_HEAP_BLOCK)


CLEAN_UP_DEADLINE_S = 4.0
"""How long a node may take to end after SIGINT or SIGTERM, or after its spin loop ends by itself: its own files
and workers, then ROS's teardown of its entities and context. Fast DDS's teardown can block for good (a CI run
saw a node wait for SIGKILL after a peer's kill -9); this is under the supervisor's stop_timeout_s (5 s), so that
such a node still stops on SIGINT instead of waiting for the escalation."""
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class CleanUpDeadline:
    """Ends the process `seconds` after arm() unless cancel() comes first, writing every thread's stack and a
    line to stderr, with exit code 0 (a node's work is over once it cleans up: it was stopped, or it finished).

    arm() is called by run_node when the spin loop ends, and by a daemon thread on the first SIGINT or SIGTERM;
    the first call counts. The thread is woken through signal.set_wakeup_fd, which CPython's C signal handler
    writes to (rclpy's handlers chain to it) even while the main thread is stuck in C code. Main thread only."""

    def __init__(self, seconds: float):
        self.seconds = seconds
        self._timer = threading.Timer(seconds, self._give_up)
        self._timer.daemon = True
        self._armed = threading.Lock()
        # A Python-level SIGTERM handler puts CPython's C handler (and so the wake-up write) behind rclpy's.
        self._sigterm_handler = signal.getsignal(signal.SIGTERM)
        if self._sigterm_handler == signal.SIG_DFL:
            signal.signal(signal.SIGTERM, lambda signum, frame: None)
        read_fd, self._write_fd = os.pipe()
        os.set_blocking(self._write_fd, False)
        self._wakeup_fd = signal.set_wakeup_fd(self._write_fd)
        threading.Thread(target=self._arm_on_signal, args=(read_fd,), daemon=True).start()

    def _arm_on_signal(self, read_fd: int) -> None:
        with os.fdopen(read_fd, "rb", buffering=0) as wakeups:
            while signals := wakeups.read(16):  # empty at cancel(): the write end is closed
                if any(signum in STOP_SIGNALS for signum in signals):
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
        print(f"[precontrol] the node did not end within {self.seconds:g} s of its stop (stacks above); "
              "exiting without the rest of its clean-up", file=sys.stderr, flush=True)
        os._exit(0)


def run_node(node_factory: Callable[[], Node], args: list[str] | None = None,
             executor_type: Callable[[], Executor] = EventsExecutor) -> int:
    """Init rclpy, build the node, freeze what start-up made out of the garbage collector's sight (gc.freeze),
    spin until SIGINT/SIGTERM or rclpy shutdown (a node that is done calls
    rclpy.try_shutdown()), clean up; ends within CLEAN_UP_DEADLINE_S of a stop signal or of the loop's end
    wherever it hangs (CleanUpDeadline); returns the exit code (0).
    Usage: `sys.exit(run_node(MyNode))`.

    EventsExecutor receives several times faster than the default executor, but in this rclpy it cannot call
    two-argument (message info) callbacks: such nodes pass executor_type=SingleThreadedExecutor. Its spin()
    ignores signals, so the loop spins once at a time and checks rclpy.ok(), which the signal handlers clear.
    """
    keep_freed_memory()
    deadline = CleanUpDeadline(CLEAN_UP_DEADLINE_S)  # before rclpy.init, whose signal handlers chain to it
    node = None
    try:
        rclpy.init(args=sys.argv if args is None else args)
        node = node_factory()
        # What start-up made (modules, the model, rclpy's objects: 300K for the policy node) leaves the cyclic
        # collector's generations: a full collection scanned it in 170-200 ms, and one came in every 60 s run
        # of bench/policy_latency.py (with one of 14 ms); frozen, none took over 0.6 ms.
        gc.freeze()
        executor = executor_type()
        executor.add_node(node)
        while rclpy.ok():
            try:
                executor.spin_once(timeout_sec=0.1)
            except Exception:
                if rclpy.ok():
                    raise
                # A callback that was running when the signal came finds its publishers' context shut down:
                # a race with the shutdown, not a failure of the node.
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
    return 0
