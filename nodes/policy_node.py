"""The policy node: a trained policy bundle driving a real (or stand-in) arm through ros2_control, safely.

    python -m nodes.policy_node --ros-args -p bundle:=bundles/reach \
        -p command_joints:="[panda_joint1, ..., panda_joint7]" [-p dry_run:=true]

In: a camera (sensor_msgs/Image, rgb8 or bgr8, any size, SensorData QoS) and /joint_states (by joint name;
extra joints ignored, missing ones reported). The encoder runs on each new image, in this process, and the
policy (its mean: deterministic) turns the newest embedding and the newest joint state into a change of the
joint targets, which nodes/safety.py turns into a command within every limit, or a hold. Commands follow the
camera: a frame is acted on as soon as it is encoded (when at least min_period_fraction of a period has passed
since the last command), and a timer at rate_hz commands in between, so that a camera slower than the rate
still gets rate_hz commands, each within the limits for the time since the previous one.
Out: std_msgs/Float64MultiArray in the controller's joint order (forward_command_controller) or a one-point
trajectory_msgs/JointTrajectory (joint_trajectory_controller); with dry_run, only to a shadow topic.
Also: `estop` input (std_msgs/Bool, True latches), services `~/estop` and `~/reset` (std_srvs/Trigger), and a
JSON status on `~/status` (std_msgs/String): state, input ages, inference latency, limit hits, counters.
"""
import array
import json
import os
import sys
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from builtin_interfaces.msg import Duration
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Bool, Float64MultiArray, String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from learner.bundle import load_bundle
from msgs_py.image import image_from_cdr, image_to_numpy
from msgs_py.joints import joint_arrays
from nodes.base import CPU_DMA_LATENCY, PrecontrolNode, hold_cpu_wakeup_latency, run_node
from nodes.frame_encoder import Embedded, EncoderWorker
from nodes.safety import RUNNING, WAITING, CommandGate, SafeCommander, make_limits

OUTPUTS = ("forward_command", "joint_trajectory")
ENCODINGS = ("rgb8", "bgr8")
GIL_SWITCH_INTERVAL_S = 0.0005
FRAME_COMMAND_SPACING = 0.8
"""Periods between two commands that frames trigger, at least: a camera faster than rate_hz does not speed the
commands up (frame commands come at most 1.25 x rate_hz; the timer waits for them)."""
MAX_TICK_WAIT = 2.5
"""Periods since the last command within which a timer tick still waits for a frame in the encoder (one tick
also waits for a frame only expected by the camera's rhythm); past it the timer commands regardless."""
NOT_ARMED = "not armed: call ~/reset (std_srvs/Trigger) to start the policy"
# Commands must arrive: reliable (readers of either reliability match a reliable writer).
RELIABLE = QoSProfile(depth=10)
# An e-stop reader that fails to match its writer is the worst case: best effort matches writers of either
# reliability and durability (a latched transient-local e-stop included).
ESTOP_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)


@dataclass
class PolicyNodeConfig:
    bundle: str = ""
    """Policy bundle directory (python -m learner.bundle export); required."""
    image_topic: str = "/camera/camera/color/image_raw"
    """Camera image topic (realsense's colour stream by default)."""
    joint_states_topic: str = "/joint_states"
    """sensor_msgs/JointState, as joint_state_broadcaster publishes it."""
    output: str = "forward_command"
    """"forward_command" (Float64MultiArray) or "joint_trajectory" (JointTrajectory, one point)."""
    command_topic: str = "/forward_position_controller/commands"
    """Where commands go (for joint_trajectory: e.g. /joint_trajectory_controller/joint_trajectory)."""
    robot_joints: list[str] = field(default_factory=list)
    """The robot's names for the policy's joints, in the bundle's order (e.g. fr3_joint1 .. for panda_joint1 ..);
    empty: the robot uses the bundle's names. /joint_states, command_joints and commands use the robot's names."""
    command_joints: list[str] = field(default_factory=list)
    """The controller's joints, in its order (robot names); each must be a policy joint. Empty: all of them."""
    rate_hz: float = 0.0
    """Command rate; 0: the bundle's control rate, 1/dt (60 Hz for PixMC). An action keeps its meaning as a
    target velocity at any rate: delta = speed x action x the time since the previous command."""
    min_period_fraction: float = 0.5
    """No two commands closer than this fraction of 1/rate_hz (the rate limiter). A newly encoded frame is acted
    on at once if that much of a period has passed since the last command (and 0.8 of one since the last frame
    did so), else as soon as that much has; the limits scale to the time since the previous command. 1.0:
    commands on the fixed-rate timer only, whose wait (up to a period) adds to the latency."""
    dry_run: bool = False
    """Publish only to shadow_topic, never to command_topic (no command publisher is created)."""
    shadow_topic: str = "~/dry_run_commands"
    """Topic of the dry-run commands (same message type as the output)."""
    max_velocity: float = 0.5
    """Arm joint velocity limit, rad/s (PixMC's policies move up to 7.5 rad/s: not on hardware)."""
    hand_max_velocity: float = 0.02
    """Velocity limit of the bundle's non-arm joints (Franka fingers: m/s)."""
    joint_max_velocity: list[float] = field(default_factory=list)
    """Per-joint velocity limits in command_joints order, replacing the two above; empty: not used."""
    max_acceleration: float = 2.0
    """Joint acceleration limit (per s^2) on the commanded motion; 0: none."""
    max_step: float = 0.0
    """Largest change of a joint's command per period (rad); 0: only the velocity limit x period."""
    limit_margin: float = 0.03
    """Fraction of each joint's range kept clear at both ends (3% keeps a real Panda inside its datasheet
    limits, which are tighter than pybullet_data's URDF)."""
    lower_limits: list[float] = field(default_factory=list)
    """Tighter lower position limits in command_joints order (the tighter of these and the bundle's wins)."""
    upper_limits: list[float] = field(default_factory=list)
    """Tighter upper position limits in command_joints order."""
    max_tracking_error: float = 0.2
    """Largest distance between a command and the measured position (rad); 0: none."""
    image_timeout: float = 0.5
    """Hold when the newest camera image is older than this (seconds, by receive time)."""
    joint_timeout: float = 0.25
    """Hold when the newest joint state is older than this (seconds, by receive time)."""
    require_arming: bool = True
    """Start e-stopped ("not armed"): hold the measured position until an operator calls ~/reset."""
    latch_watchdog: bool = False
    """A stale input e-stops (latched until ~/reset) instead of holding until the inputs are fresh again."""
    estop_topic: str = "/estop"
    """std_msgs/Bool: True latches an e-stop hold until ~/reset."""
    status_rate_hz: float = 5.0
    """JSON status messages per second on ~/status (also sent on every state change)."""
    trajectory_point_time: float = 0.0
    """time_from_start of the trajectory point (seconds); 0: one command period."""
    precision: str = "auto"
    """Encoder precision: "auto" (bf16 where the CPU/GPU computes it natively), "fp32" or "bf16"."""
    device: str = "cpu"
    """Torch device for the encoder ("cpu", "cuda")."""
    torch_threads: int = 1
    """CPU threads for inference (torch, and the encoder's ONNX Runtime)."""
    encoder_runtime: str = "fastest"
    """"fastest": whichever of the three below encodes a frame fastest here, measured at start-up (seconds);
    "onnxruntime-int8" (CPU, int8 weights, embeddings within 2% of fp32's or not chosen; on this project's 2-core
    machine the fastest for the CPU default), "onnxruntime" (CPU, fp32) or "torch" (at `precision`; bf16 wins
    for ViT-S/16@224 on CPU, and the one for a GPU)."""
    cpu_wakeup_latency_us: int = 0
    """While the node runs, keep every CPU's wake-up latency at most this (Linux PM QoS, /dev/cpu_dma_latency:
    0 means idle CPUs poll instead of sleeping, as in real-time control set-ups); -1 leaves the system's
    setting. Needs write access to that file (root, or a udev rule); without it the node warns and runs on.
    On this project's 2-core VM, without it the CPU default's latency from image to command was 0.6-2.0 ms
    longer at p50 in seven side-by-side pairs of bench/policy_latency.py runs, and 0.4-5.1 ms at p99 in six
    of them; idle CPUs then draw full power."""
    realtime_priority: int = 40
    """SCHED_FIFO priority (1-99) of the threads that take a frame to a command (the command timer's and the
    encoder's), so that other processes do not preempt them; 0 leaves them to normal scheduling. Below
    ros2_control's controller manager (50 by default). Needs CAP_SYS_NICE or an rtprio limit (limits.conf, e.g.
    `@realtime - rtprio 98`); without it the node warns and runs on. On this project's 2-core VM the CPU
    default's image-to-command p99 was lower with it in six of seven side-by-side pairs of bench/policy_latency.py
    runs (7.9-11.2 against 8.6-13.8 ms), and the encoder's wall time then equals its CPU time."""
    trace: bool = False
    """Publish ~/trace, a JSON per command: its number, the fraction of a period since the previous one and, for
    the first command from each image, that image's stamp and age (bench/policy_latency.py, the tests);
    Float64MultiArray commands then carry their number in layout.data_offset."""


def percentiles(values) -> dict[str, float]:
    values = tuple(values)  # one C-level copy: the encoder thread may append meanwhile
    if not values:
        return {"p50": None, "p99": None}
    p50, p99 = np.percentile(np.asarray(values), [50, 99])
    return {"p50": round(float(p50), 3), "p99": round(float(p99), 3)}


class PolicyNode(PrecontrolNode):
    def __init__(self):
        super().__init__("policy", PolicyNodeConfig)
        cfg = self.config
        if not cfg.bundle:
            raise ValueError("parameter 'bundle' is required: the directory written by python -m learner.bundle export")
        if cfg.status_rate_hz <= 0:
            raise ValueError(f"parameter 'status_rate_hz' must be positive, got {cfg.status_rate_hz}")
        if cfg.output not in OUTPUTS:
            raise ValueError(f"parameter 'output' must be one of {OUTPUTS}, got {cfg.output!r}")
        if not 0 <= cfg.realtime_priority <= 99:
            raise ValueError(f"parameter 'realtime_priority' must be 0 (off) or 1-99, got {cfg.realtime_priority}")
        self.wakeup_latency_fd = self._hold_wakeup_latency(cfg.cpu_wakeup_latency_us)
        torch.set_num_threads(cfg.torch_threads)
        # Every torch op releases and retakes the GIL; with the encoder thread busy, each retake may wait a whole
        # switch interval (5 ms by default), which made command periods late under load. 0.5 ms bounds that.
        sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        if not 0.0 < cfg.min_period_fraction <= 1.0:
            raise ValueError(f"parameter 'min_period_fraction' must be in (0, 1], got {cfg.min_period_fraction}")
        self.bundle = load_bundle(cfg.bundle, precision=cfg.precision, device=cfg.device,
                                  runtime=cfg.encoder_runtime, threads=cfg.torch_threads)
        self.get_logger().info(self.bundle.summary())
        self.warm_up_encoder()
        joints = self.robot_joints = tuple(cfg.robot_joints) or self.bundle.joint_names
        if len(joints) != len(self.bundle.joint_names) or len(set(joints)) != len(joints):
            raise ValueError(f"parameter 'robot_joints' needs {len(self.bundle.joint_names)} distinct names, one per "
                             f"policy joint {list(self.bundle.joint_names)}; got {list(joints)}")
        self.command_joints = tuple(cfg.command_joints) or joints
        unknown = [j for j in self.command_joints if j not in joints]
        if unknown:
            raise ValueError(f"command_joints {unknown} are not joints of the policy ({list(joints)})")
        self.command_index = np.array([joints.index(j) for j in self.command_joints], np.intp)
        self.rate_hz = cfg.rate_hz or 1.0 / self.bundle.action.dt
        self.commander = SafeCommander(self._limits(), CommandGate(cfg.image_timeout, cfg.joint_timeout,
                                                                   cfg.latch_watchdog), cfg.min_period_fraction)
        if cfg.require_arming:
            self.commander.gate.estop(NOT_ARMED)
        lim = self.commander.filter.limits
        self.get_logger().info(
            f"commanding {list(self.command_joints)} at {self.rate_hz:.1f} Hz on "
            f"{self.resolve_topic_name(cfg.shadow_topic if cfg.dry_run else cfg.command_topic)} ({cfg.output}"
            f"{', DRY RUN' if cfg.dry_run else ''}); per-step limit {np.round(lim.max_step, 5).tolist()}, "
            f"positions {np.round(lim.lower, 3).tolist()} .. {np.round(lim.upper, 3).tolist()}, tracking error "
            f"{lim.max_tracking_error}, timeouts: camera {cfg.image_timeout} s, joints {cfg.joint_timeout} s")

        self.embedded: Embedded | None = None  # replaced whole by the encoder thread, read by the timer
        # Commands come from the timer (executor thread) and from newly encoded frames (encoder thread).
        self.command_lock = threading.Lock()
        self.last_command_time = self.last_frame_command_time = -float("inf")
        self.fraction = 1.0  # of a period since the previous command: the command being computed
        self.used_sequence = -1
        self.non_finite_embeddings = 0  # counted by the encoder thread (self.counts belongs to the executor's)
        self.position = self.velocity = self.joint_time = None
        self.missing_joints: list[str] = []
        self.counts: Counter[str] = Counter()
        self.embed_ms, self.embed_cpu_ms, self.act_ms = deque(maxlen=300), deque(maxlen=300), deque(maxlen=300)
        # Only now, after the seconds of loading and warm-up; the encoder thread inherits it.
        self.realtime_priority = self._schedule_realtime(cfg.realtime_priority)
        self.encoder_worker = EncoderWorker(self.bundle.embed, self.on_embedding, self.get_logger())

        message_type = Float64MultiArray if cfg.output == "forward_command" else JointTrajectory
        self.command_publisher = self.create_publisher(
            message_type, cfg.shadow_topic if cfg.dry_run else cfg.command_topic, RELIABLE)
        self.status_publisher = self.create_publisher(String, "~/status", RELIABLE)
        self.trace_publisher = self.create_publisher(String, "~/trace", QoSProfile(depth=100)) if cfg.trace else None
        # Raw: frames are read in place from their bytes (msgs_py.image.image_from_cdr), half the time of rclpy's
        # conversion for a 640x480 frame.
        self.subscribe(Image, cfg.image_topic, self.on_image, qos_profile_sensor_data, raw=True)
        self.subscribe(JointState, cfg.joint_states_topic, self.on_joint_state, qos_profile_sensor_data)
        self.subscribe(Bool, cfg.estop_topic, self.on_estop, ESTOP_QOS)
        self.estop_topic = self.resolve_topic_name(cfg.estop_topic)
        self.create_service(Trigger, "~/estop", self.on_estop_service)
        self.create_service(Trigger, "~/reset", self.on_reset_service)
        self.command_timer = self.create_timer(1.0 / self.rate_hz, lambda: self.command(from_frame=False))
        self.create_timer(1.0 / cfg.status_rate_hz, self.publish_status)

    def _schedule_realtime(self, priority: int) -> int | None:
        """This thread, and those it starts from now on, under SCHED_FIFO at `priority` -> the priority held, or
        None."""
        if priority == 0:
            return None
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except OSError as error:
            self.get_logger().warning(
                f"cannot run the command and encoder threads SCHED_FIFO at priority {priority} ({error}); other "
                "processes may preempt them between a frame and its command. Give this user an rtprio limit "
                "(limits.conf) or CAP_SYS_NICE, or set realtime_priority:=0")
            return None
        self.get_logger().info(f"command and encoder threads run SCHED_FIFO at priority {priority}")
        return priority

    def _hold_wakeup_latency(self, microseconds: int) -> int | None:
        """The PM QoS request of cpu_wakeup_latency_us (its open file descriptor), or None."""
        if microseconds < 0:
            return None
        try:
            fd = hold_cpu_wakeup_latency(microseconds)
        except OSError as error:
            self.get_logger().warning(
                f"cannot hold the CPUs' wake-up latency at {microseconds} us ({CPU_DMA_LATENCY}: {error}); they may "
                "sleep deeply between frames, which added 0.6-2 ms to the latency p50 on the project's test "
                "machine. Run as root or give this user write access to it, or set cpu_wakeup_latency_us:=-1")
            return None
        self.get_logger().info(f"holding the CPUs' wake-up latency at {microseconds} us ({CPU_DMA_LATENCY}) "
                               "while running")
        return fd

    def _limits(self):
        cfg, bundle = self.config, self.bundle
        n = len(self.command_joints)
        lower = bundle.observation.lower[self.command_index]
        upper = bundle.observation.upper[self.command_index]
        arm = set(bundle.meta["observation"].get("arm_joints", bundle.joint_names))
        velocity = np.array([cfg.max_velocity if bundle.joint_names[i] in arm else cfg.hand_max_velocity
                             for i in self.command_index])
        for name, values in (("joint_max_velocity", cfg.joint_max_velocity), ("lower_limits", cfg.lower_limits),
                             ("upper_limits", cfg.upper_limits)):
            if values and len(values) != n:
                raise ValueError(f"parameter {name!r} needs {n} values (command_joints order), got {len(values)}")
        if cfg.joint_max_velocity:
            velocity = np.array(cfg.joint_max_velocity)
        limits = make_limits(self.command_joints, lower, upper, self.rate_hz, velocity, cfg.max_acceleration,
                             cfg.max_step, cfg.limit_margin, cfg.max_tracking_error)
        # User limits may only tighten: the margin-shrunk bundle limits still apply.
        new_lower = np.maximum(limits.lower, cfg.lower_limits) if cfg.lower_limits else limits.lower
        new_upper = np.minimum(limits.upper, cfg.upper_limits) if cfg.upper_limits else limits.upper
        if np.any(new_upper <= new_lower):
            raise ValueError(f"position limits leave no room: lower {new_lower.tolist()}, upper {new_upper.tolist()}")
        return replace(limits, lower=new_lower, upper=new_upper)

    def warm_up_encoder(self) -> None:
        """One frame through the encoder before any input arrives, so that the first camera frame does not pay
        for the runtime's first-call set-up."""
        size, started = self.bundle.encoder.image_size, time.perf_counter()
        self.bundle.embed(np.zeros((size, size, 3), np.uint8))
        measured = ", ".join(f"{k} {v:.1f} ms" for k, v in self.bundle.encoder_ms_per_frame.items())
        self.get_logger().info(f"encoder runtime {self.bundle.encoder.runtime}"
                               + (f" (per frame here: {measured})" if measured else "")
                               + f"; first frame {1e3 * (time.perf_counter() - started):.0f} ms")

    # ------------------------------------------------------------------------------------------ inputs

    def on_image(self, data: bytes) -> None:
        msg = image_from_cdr(data)
        if msg.encoding not in ENCODINGS:
            self.counts["rejected_images"] += 1
            self.get_logger().error(
                f"refusing camera images with encoding {msg.encoding!r} ({self.counts['rejected_images']} so far): "
                f"the policy needs one of {ENCODINGS}; holding until they arrive", throttle_duration_sec=5.0)
            return
        pixels = image_to_numpy(msg)  # validates sizes; BGR is swapped after resizing, where it is cheap
        self.encoder_worker.submit(pixels, msg.encoding == "bgr8", msg.header.stamp, time.monotonic())
        self.counts["images"] += 1

    def on_embedding(self, embedded: Embedded, seconds: float, cpu_seconds: float) -> None:
        """Called by the encoder thread with each finished embedding (wall and this thread's CPU time)."""
        self.embed_ms.append(1e3 * seconds)
        self.embed_cpu_ms.append(1e3 * cpu_seconds)
        if not np.all(np.isfinite(embedded.embedding)):  # the watchdog holds on the previous one going stale
            self.non_finite_embeddings += 1
            self.get_logger().error("the encoder produced a non-finite embedding; dropped", throttle_duration_sec=5.0)
            return
        self.embedded = embedded
        if self.config.min_period_fraction < 1.0:
            allowed_at = self.command(from_frame=True)
            if allowed_at is not None:  # a timer tick just went: act on this frame once the limiter allows
                time.sleep(max(0.0, allowed_at - time.monotonic()))
                self.command(from_frame=True)

    def on_joint_state(self, msg: JointState) -> None:
        try:
            position, velocity = joint_arrays(msg, list(self.robot_joints))  # -> the bundle's order
        except ValueError:
            self.missing_joints = [j for j in self.robot_joints if j not in msg.name]
            raise
        if not np.all(np.isfinite(position)) or (velocity is not None and not np.all(np.isfinite(velocity))):
            raise ValueError("joint state has non-finite positions or velocities")
        if velocity is None:  # the proprio needs velocities: zero is the honest guess for a robot holding still
            velocity = np.zeros_like(position)
            self.get_logger().warning("joint states carry no velocities; the policy sees zeros",
                                      throttle_duration_sec=30.0)
        self.position, self.velocity, self.joint_time = position, velocity, time.monotonic()
        self.missing_joints = []

    def on_estop(self, msg: Bool) -> None:
        was = self.commander.gate.estop_input
        self.commander.gate.set_estop_input(bool(msg.data))
        if bool(msg.data) != was:
            self.get_logger().warning(f"e-stop input {'ACTIVE' if msg.data else 'released (reset to resume)'}")

    def on_estop_service(self, request, response):
        self.commander.gate.estop("e-stop service")
        self.get_logger().warning("e-stop engaged by service")
        response.success, response.message = True, "e-stopped: holding until ~/reset"
        return response

    def on_reset_service(self, request, response):
        response.success, response.message = self.commander.gate.reset()
        self.get_logger().warning(f"reset requested: {response.message}")
        return response

    # ----------------------------------------------------------------------------------------- command

    def propose(self, previous: np.ndarray) -> np.ndarray:
        """The policy's next target for the command joints: previous command + its delta."""
        started = time.perf_counter()
        action = self.bundle.act(self.current.embedding, self.position, self.velocity)
        self.act_ms.append(1e3 * (time.perf_counter() - started))
        return previous + self.bundle.action.delta(action, self.fraction / self.rate_hz)[self.command_index]

    def command(self, from_frame: bool) -> float | None:
        """Command now, from a newly encoded frame (encoder thread) or the timer, if the rate limiter allows.
        -> for a frame refused only because the previous command was less than min_period_fraction of a period
        ago, the time.monotonic() at which it may go (the encoder thread waits for it: the timer's next tick
        would be up to a period later); else None.

        A frame goes at once when min_period_fraction of a period has passed since the last command and
        FRAME_COMMAND_SPACING since the last frame's, and restarts the timer, which so falls in step with the
        camera. The timer waits for a frame in the encoder that is about to be ready (by the recent encoding
        times), and once for one the camera's rhythm says is about to arrive: its own tick would act on the
        previous frame, and delay that frame's command by the rate limiter's spacing. With min_period_fraction
        1, only the timer commands, a period at a time."""
        with self.command_lock:
            minimum = self.config.min_period_fraction
            if minimum == 1.0:
                self.fraction = 1.0
                self.on_tick_guarded()
                return None
            period, now = 1.0 / self.rate_hz, time.monotonic()
            elapsed = now - self.last_command_time
            if from_frame and now - self.last_frame_command_time < FRAME_COMMAND_SPACING * period:
                return None  # a camera faster than the rate: the timer takes this frame
            if elapsed < minimum * period:  # for the timer: a frame's command went after this tick was due
                if not from_frame:
                    return None
                self.counts["frame_commands_deferred"] += 1
                return self.last_command_time + minimum * period
            if from_frame:
                self.last_frame_command_time = now
                self.command_timer.reset()  # the next tick a period from now: in step with the camera
            elif elapsed < MAX_TICK_WAIT * period and self.encoder_worker.ready_within(
                    0.5 * period, by_rhythm=elapsed < 1.5 * period):
                self.counts["ticks_waiting_for_frame"] += 1
                return
            self.fraction = min(1.0, max(minimum, elapsed / period))
            self.last_command_time = now  # the start of this command: the limiter's clock
            self.on_tick_guarded()

    def on_tick_guarded(self) -> None:
        try:
            self.on_tick()
        except Exception as error:  # a bug here must not end the node: the next period tries again
            self.counts["tick_errors"] += 1
            self.get_logger().error(f"command period failed ({self.counts['tick_errors']} so far): "
                                    f"{type(error).__name__}: {error}", throttle_duration_sec=1.0)

    def on_tick(self) -> None:
        measured = None if self.position is None else self.position[self.command_index]
        embedded = self.current = self.embedded  # one snapshot per tick: the thread may replace it meanwhile
        image_time = None if embedded is None else embedded.received
        tick = self.commander.tick(time.monotonic(), image_time, self.joint_time, measured, self.propose,
                                   self.fraction)
        if tick.changed:
            line = f"state {tick.state}" + (f": {tick.reason}" if tick.reason else "")
            if tick.state in (RUNNING, WAITING):  # rclpy wants one severity per call site
                self.get_logger().info(line)
                if tick.state == RUNNING and not self.count_publishers(self.estop_topic):
                    self.get_logger().warning(f"nothing publishes {self.estop_topic}: the e-stop input is not "
                                              "connected (the ~/estop service still works)")
            else:
                self.get_logger().warning(line + (" (holding the measured position)" if tick.command is not None
                                                  else " (no measured position to hold yet: sending nothing)"))
            self.publish_status()
        if tick.command is None:
            return
        if not np.all(np.isfinite(tick.command)):  # cannot happen past SafeCommander; never publish one anyway
            self.counts["non_finite_blocked"] += 1
            return
        self.counts["commands"] += 1
        message = self.command_message(tick.command)
        if self.trace_publisher is not None and self.config.output == "forward_command":
            # Names the command for ~/trace readers; forward_command_controller ignores the layout.
            message.layout.data_offset = self.counts["commands"] % 2**32
        self.command_publisher.publish(message)
        trace = {"command": self.counts["commands"], "fraction": self.fraction, "published_ns": time.time_ns()}
        if tick.state == RUNNING and embedded.sequence != self.used_sequence:
            self.used_sequence = embedded.sequence
            now = time.monotonic()
            trace.update(image_stamp_ns=embedded.stamp.sec * 10**9 + embedded.stamp.nanosec,
                         image_to_command_ms=1e3 * (now - embedded.received),
                         # where that time went: waiting for the encoder, encoding, waiting for a command slot
                         wait_ms=1e3 * (embedded.started - embedded.received),
                         encode_ms=1e3 * (embedded.finished - embedded.started),
                         embedded_to_command_ms=1e3 * (now - embedded.finished))
        if self.trace_publisher is not None:
            self.trace_publisher.publish(String(data=json.dumps(trace)))

    def command_message(self, command: np.ndarray):
        if self.config.output == "forward_command":
            return Float64MultiArray(data=array.array("d", command.tobytes()))
        seconds = self.config.trajectory_point_time or 1.0 / self.rate_hz
        point = JointTrajectoryPoint(positions=array.array("d", command.tobytes()),
                                     time_from_start=Duration(sec=int(seconds), nanosec=int(seconds % 1 * 1e9)))
        return JointTrajectory(joint_names=list(self.command_joints), points=[point])

    def status(self) -> dict:
        now = time.monotonic()
        commander = self.commander

        def age(t):
            return None if t is None else round(now - t, 4)
        return {
            "state": commander.state, "reason": commander.reason, "dry_run": self.config.dry_run,
            "mode": "dry-run" if self.config.dry_run else "live",
            "rate_hz": self.rate_hz, "command_joints": list(self.command_joints),
            "image_age_s": age(None if self.embedded is None else self.embedded.received),
            "joint_age_s": age(self.joint_time),
            "estop_input": commander.gate.estop_input, "estop_latched": commander.gate.estop_reason is not None,
            "estop_publishers": self.count_publishers(self.estop_topic),
            # embed_cpu: the encoder thread's own CPU time, what embed would be on an otherwise idle core.
            "encoder_runtime": self.bundle.encoder.runtime,
            "cpu_wakeup_latency_us": None if self.wakeup_latency_fd is None else self.config.cpu_wakeup_latency_us,
            "realtime_priority": self.realtime_priority,
            "inference_ms": {"embed": percentiles(self.embed_ms), "embed_cpu": percentiles(self.embed_cpu_ms),
                             "policy": percentiles(self.act_ms)},
            "limit_hits": dict(commander.filter.hits), "counts": {**self.counts, **commander.counts},
            "malformed_messages": dict(self.malformed_messages), "missing_joints": self.missing_joints,
            "frames_skipped": self.encoder_worker.skipped, "non_finite_embeddings": self.non_finite_embeddings,
        }

    def publish_status(self) -> None:
        self.status_publisher.publish(String(data=json.dumps(self.status())))

    def destroy_node(self):
        self.encoder_worker.close()
        if self.wakeup_latency_fd is not None:
            os.close(self.wakeup_latency_fd)
            self.wakeup_latency_fd = None
        super().destroy_node()


def main() -> None:
    try:
        sys.exit(run_node(PolicyNode))
    except (ValueError, FileNotFoundError) as error:  # a bad bundle or parameter: say which, no traceback
        print(f"policy node: {error}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
