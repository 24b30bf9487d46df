"""Every configuration key of the rig: type, default, bounds and documentation.

docs/config.md is generated from this table (and a test checks it is current).
"""

from __future__ import annotations

import math
from typing import Any

from protocol.config_keys import B, F, I, Key, S, V
from protocol.topics import LOCKSTEP_ALL
from rig.services import interface, names

SERVICES = names()  # the registered services (rig/services.py), in registration order


TONE = {
    "amplitude": F(0.0, "Amplitude a_i (m).", min=0.0),
    "frequency_hz": F(0.0, "Frequency f_i (Hz); omega_i = 2 pi f_i in eq 22.", min=0.0),
    "phase": F(0.0, "Phase phi_i (rad); the paper's Fig 1 sine is phase = -pi/2."),
    "start": F(0.0, "Time the term switches on (s).", min=0.0),
    "stop": F(math.inf, "Time the term switches off (s); inf = never.", min=0.0),
    "ramp": F(0.0, "Smooth (quintic smoothstep) taper at start and stop (s), keeps z_G C2 as the paper assumes.",
              min=0.0),
}
LATERAL_TONE = {
    "axis": S("x", "World axis of the lateral motion.", ("x", "y")),
    **TONE,
    "velocity": F(0.0, "Constant-velocity segment (m/s) inside [start, stop) with ramps, instead of a "
                  "sinusoid (amplitude and frequency are then ignored)."),
}

LINK = {
    "topic": S("", "Key expression of the shaped topic (exact key)."),
    "subscriber": S("*", "Service whose subscription is shaped; * = every subscriber."),
    "latency_ms": F(0.0, "Added delay (ms), exact in sim time in lockstep.", min=0.0),
    "jitter_ms": F(0.0, "Uniform jitter half-width (ms); the delay is clipped at 0.", min=0.0),
    "drop": F(0.0, "Drop probability (0..1).", min=0.0, max=1.0),
    "rate_hz": F(0.0, "Rate limit (Hz), 0 = none.", min=0.0),
    "rate_mode": S("decimate", "decimate: pass a message only if 1/rate has elapsed since the last one; "
                   "hold: sample-and-hold at the instants k/rate.", ("decimate", "hold")),
    "start": F(0.0, "Scenario time (s) from which the shaping applies, by publication time; before it the "
               "link is untouched.", min=0.0),
    "stop": F(math.inf, "Scenario time (s) from which the link is untouched again; inf = never.", min=0.0),
}

SERVICE = {
    "enabled": B(True, "Start this service. `rig up --without NAME` sets it false."),
    "restart": S("on-failure", "Restart policy when the process dies.", ("never", "on-failure", "always")),
    "max_restarts": I(3, "Restarts allowed before the run fails.", min=0),
    "command": Key("strs", [], "Command prefix the supervisor puts before `python -m rig.supervise.runner NAME "
                   "CONFIG`, e.g. [\"ip\", \"netns\", \"exec\", \"vehicle\"] to run the service in another network "
                   "namespace, or an ssh command line."),
    "zenoh_config": S("", "Zenoh JSON5 config of this service (its own TLS certificate or user for access "
                      "control); empty = zenoh.config."),
    "standby": B(True, "Real time: keep a standby process of this service beside it (imported, its Zenoh "
                 "session open, at the normal policy) and restart the service by promoting it: back in tens "
                 "of ms instead of a new interpreter's start-up; a new standby starts once the service is up "
                 "again. Not with restart = never, nor in lockstep."),
}

def service_schema(name: str) -> dict[str, Key]:
    """SERVICE with the defaults that `name` declares (protocol.interface: enabled, real-time scheduling).

    The control chain runs SCHED_FIFO, the vehicle plant (the flight controller's stand-in) highest; the
    recorder runs SCHED_FIFO below the whole chain (a CPU hog at the normal policy must not starve it
    into losing messages); the ground station keeps the normal policy (docs/realtime.md)."""
    decl = interface(name)
    sched = decl.sched
    policy, priority, nice, lock = sched.policy, sched.priority, sched.nice, sched.mlockall
    return {
        **SERVICE,
        "enabled": B(decl.enabled, SERVICE["enabled"].doc),
        "sched": S(policy, "Real time: scheduling policy of every thread of the service once it is up. fifo, rr: "
                   "SCHED_FIFO or SCHED_RR at `priority` where permitted (root, CAP_SYS_NICE or RLIMIT_RTPRIO), "
                   "else the normal policy at `nice` (logged); other: the normal policy at `nice`. Lockstep "
                   "runs keep the normal policy.", ("fifo", "rr", "other")),
        "priority": I(priority, "Real time: SCHED_FIFO / SCHED_RR priority (1-99, higher runs first).", min=1,
                      max=99),
        "nice": I(nice, "Real time: nice level under sched = other, and the fallback of fifo / rr where they "
                  "are not permitted (a level below the current one needs CAP_SYS_NICE or RLIMIT_NICE; "
                  "else the level stays, logged).", min=-20, max=19),
        "cpus": S("", "Real time: CPUs the service's threads may run on, as `taskset -c` takes them (\"1\", "
                  "\"0-1\", \"0,2\"); empty = every CPU."),
        "mlockall": B(lock, "Real time: lock the process's memory, present and future (mlockall "
                      "MCL_CURRENT | MCL_FUTURE: no page faults on the hot path) where permitted (CAP_IPC_LOCK "
                      "or RLIMIT_MEMLOCK), else logged."),
    }

SCHEMA: dict[str, Any] = {
    "run": {
        "duration": F(60.0, "Run length (s of sim time in lockstep, wall time in real time); the run "
                      "also ends scenario.stop_after_touchdown s after touchdown.", min=0.0),
        "seed": I(1, "Seed of every random source (noise, jitter, drops, textures).", min=0),
        "min_free_mb": F(100.0, "Free space (MB) a run leaves on the file system of its folder: below it the "
                         "recorder finishes rig.mcap with a recorder.stopped event and records nothing more, "
                         "while the rig flies on (the summary lists the run as incomplete, `rig up` exits 4); "
                         "the ground station closes ground.rrd below twice it (ground.viewer = none: with a "
                         "live viewer it goes on); `rig up` does not start below it. 0 = write until the disk "
                         "refuses (rig.mcap is then left as its complete chunks).", min=0.0),
        "clock": S("lockstep", "lockstep: simulated clock, deterministic, faster than real time; "
                   "realtime: wall clock (needed with hardware).", ("lockstep", "realtime")),
        "out": S("", "Output folder; empty = a new folder under runs/."),
        "startup_timeout": F(60.0, "Seconds to wait for every service to come up (a service that exits is "
                             "reported at once; this bounds one that hangs). Seven Python processes importing at "
                             "once on a slow or busy 2-core machine took more than 20 s.", min=0.1),
        "liveliness_grace": F(1.0, "Real time: a service whose liveliness token is gone this long while its "
                              "process runs is killed and handled by its restart policy (s); judged from the "
                              "token's first coming, or run.startup_timeout after the start if it never came.",
                              min=0.0),
        "epoch_ns": I(0, "Set by the supervisor in real time: the Unix time (ns) of scenario time 0, "
                      "shared by every service; 0 in lockstep.", min=0),
        "clock_offset_ns": I(0, "Set by the supervisor in real time: wall clock minus monotonic clock (ns) at its "
                             "start; every rig process on its host (run.clock_boot_id) keeps this clock, which "
                             "never steps with the wall clock (rig.runtime.clock); 0: each reads its own.", min=0),
        "clock_boot_id": S("", "Set by the supervisor in real time: the kernel boot id of its host, on which "
                           "run.clock_offset_ns is valid."),
        "supervisor": S("", "Set by the supervisor: its process (boot id, pid, start time); the services it "
                        "starts stop when that process is gone, also behind a command prefix such as sudo."),
        "fork_start": B(True, "Lockstep, distributed: start each service as a fork of the supervisor, "
                        "which has imported what they share (rig.supervise.forked), instead of a new "
                        "interpreter; still one OS process per service. Lockstep, --in-process: the "
                        "observers (recorder, ground station) in a forked child fed through a pipe, off "
                        "the loop's interpreter lock (rig.supervise.sink_process)."),
        "stop_timeout": F(3.0, "Seconds between SIGTERM and SIGKILL at shutdown.", min=0.1),
        "missing_topics": S("fail", "Real time: a topic that a running service consumes and that had no "
                            "publisher within run.startup_timeout after start-up (a service left out with "
                            "--without and no adapter) fails the run (fail), is only reported (warn), or is "
                            "not checked (off).", ("fail", "warn", "off")),
        "switch_interval_ms": F(0.5, "Real time: interpreter lock switch interval of every rig process (ms, "
                                "sys.setswitchinterval), the longest a Zenoh thread with a message waits "
                                "for a thread busy in Python; Python's default, 5 ms, adds milliseconds to "
                                "every hop of the control loop. Lockstep keeps the default (15-20 % faster).",
                                min=0.01),
    },
    "zenoh": {
        "endpoint": S("tcp/127.0.0.1:7447", "Endpoint of the rig: the supervisor listens here, services "
                      "and tools (rig cmd, rig top, adapters) connect here."),
        "mode": S("peer", "Zenoh mode of the services.", ("peer", "client")),
        "config": S("", "Path to a Zenoh JSON5 config for deployments (deploy/); overrides mode, "
                    "endpoint listening and connecting are still set from zenoh.endpoint."),
        "listen": B(True, "The supervisor listens on zenoh.endpoint (false when a router provides it)."),
        "lease_ms": I(2000, "Zenoh link lease (ms, transport/link/tx/lease, 4 keep-alives per lease): a process "
                      "that stops answering (frozen, cut off) loses its links and liveliness token after this "
                      "long, then the supervisor acts after run.liveliness_grace; 0 = Zenoh's default (10 s) "
                      "or the deployment config's.", min=0),
    },
    "ros2": {
        "domain_id": I(-1, "ROS 2 domain id of the rig's topics (the first chunk of their rmw_zenoh keys, "
                       "docs/ros2.md); -1 = the ROS_DOMAIN_ID environment variable, else 0.", min=-1),
    },
    "lockstep": {
        "window": F(0.5, "Longest stretch of sim time (s) one step may grant a service ahead of the slowest "
                    "one (bounds batch sizes; results do not depend on it, except the counters on rig/links, which "
                    "count what was routed so far, a source's lead included).", min=1e-6),
        "ack_timeout": F(30.0, "Seconds the clock master waits for a step acknowledgement.", min=0.1),
        "clock_hz": F(100.0, "Rate at which rig/clock is published (sim Hz).", min=0.0),
        "gc_threshold": I(20000, "Lockstep: for the run, every process of the rig freezes its start-up objects "
                          "(gc.freeze) and collects its youngest generation past this many net allocations "
                          "(Python's default: 700) instead of every few hundred message objects "
                          "(rig.runtime.gc_batch); 0 = Python's collector as it is.", min=0),
        "trace": B(False, "Time every step on the host's monotonic clock (the master's put, the transit, "
                   "the service's work, its acknowledgement, the way back) and write the breakdown to "
                   "lockstep_profile.json (one host; `rig up --trace-steps`)."),
    },
    "services": {name: Key("table", None, f"Process settings of {name}.", schema=service_schema(name))
                 for name in SERVICES},
    "realtime": {
        "trace": B(False, "Real time: every node keeps the timing of its last deliveries, publications and timer "
                   "ticks (per topic and timer, 4096 each) and answers them on rig/param/NAME?trace; "
                   "bench/chain_latency.py links them into per-command exposure -> thrust latencies."),
        "enabled": B(True, "Real time: apply each service's scheduling settings (services.NAME.sched, "
                     "priority, nice, cpus, mlockall) and keep the garbage collector off the hot path; "
                     "false = every process as Python and the kernel start it."),
        "gc": S("idle", "Real time: idle = gc.freeze() once the service is up (start-up objects are never "
                "scanned again), automatic collection only past gc_threshold new objects, and young "
                "generations collected while the executor waits for its next action (gc_idle_ms); "
                "default = Python's collector as it is.", ("idle", "default")),
        "gc_threshold": I(20000, "Real time, gc = idle: allocations (net) that trigger an automatic collection "
                          "of the youngest generation in whatever thread allocates (Python's default: 700); "
                          "a backstop when the executor is never idle.", min=100),
        "supervisor_priority": I(40, "Real time: SCHED_FIFO priority of the supervisor's threads (its watch of "
                                 "the processes, the promotion of standbys, the Zenoh router), below the control "
                                 "chain and above the normal policy (CPU hogs); the services it starts begin at "
                                 "the normal policy (SCHED_RESET_ON_FORK); 0 = the normal policy. Where not "
                                 "permitted: the normal policy, logged.", min=0, max=99),
        "gc_idle_ms": F(2.0, "Real time, gc = idle: the executor collects when its next action is at least "
                        "this far away (ms) and young objects have accumulated.", min=0.0),
        "runaway_s": F(5.0, "Real time: a thread of a service at a real-time policy (fifo, rr) that runs this "
                       "long (s of CPU) without sleeping (RLIMIT_RTTIME), or one callback of its executor that "
                       "uses this much CPU (a Python loop that never returns), ends its process: SIGXCPU, "
                       "every thread's traceback in the service's log; the supervisor restarts the service. "
                       "0 = no limit. Set once the service is up.", min=0.0),
        "timer_stall_ms": F(50.0, "Real time: a timer tick later than this and than one period (the process "
                            "stalled: a busy machine, a paused VM) is not run; the timer rejoins its grid after "
                            "the inputs that came meanwhile, instead of running every missed tick at once with "
                            "its old inputs. 0 = every missed tick runs (ms).", min=0.0),
    },
    "links": Key("tables", [], "Link shaping: one table per shaped topic (and optionally subscriber).",
                 schema=LINK),
    "vehicle": {
        "model": S("rigid", "rigid: eqs 1-4 with an inner attitude loop; translational: eq 5 alone.",
                   ("rigid", "translational")),
        "mass": F(0.85, "Mass m (kg); the paper's X4-flyer is 0.85 kg.", min=1e-3),
        "gravity": F(9.81, "Gravity g (m/s^2).", min=0.0),
        "inertia": V((0.0082, 0.0082, 0.0149), "Diagonal inertia (kg m^2)."),
        "step_hz": F(240.0, "Fixed internal integration rate (Hz), >= 100; a multiple of the publication "
                     "rates keeps every event on the integration grid (240: the IMU's rate).", min=100.0),
        "odom_rate_hz": F(120.0, "Rate of rig/vehicle/odom (Hz).", min=1.0),
        "imu_rate_hz": F(240.0, "Rate of rig/vehicle/imu (Hz).", min=1.0),
        "initial_position": V((0.0, 0.0, -2.0), "Initial position (m, world NED; z = -2 is 2 m up)."),
        "initial_velocity": V((0.0, 0.0, 0.0), "Initial velocity (m/s, world NED)."),
        "initial_yaw": F(0.0, "Initial yaw (rad)."),
        "disturbance": V((0.0, 0.0, 0.0), "Constant disturbance Delta (N, world NED) of eq 2."),
        "disturbance_drift": V((0.0, 0.0, 0.0), "Linear drift of Delta (N/s)."),
        "gust_std": F(0.0, "Gust standard deviation (N) per axis.", min=0.0),
        "gust_tau": F(1.0, "Gust correlation time (s).", min=1e-3),
        "thrust_min": F(0.0, "Minimum thrust (N).", min=0.0),
        "thrust_max": F(20.0, "Maximum thrust (N).", min=0.0),
        "max_tilt_deg": F(35.0, "Maximum tilt of the thrust direction (deg).", min=0.0, max=89.0),
        "attitude_wn": F(25.0, "Natural frequency of the inner attitude loop (rad/s).", min=0.1),
        "attitude_zeta": F(0.9, "Damping of the inner attitude loop.", min=0.0),
        "gear_height": F(0.05, "Landing-gear height below the camera centre (m): touchdown at h = this.",
                         min=0.0),
        "command_timeout": F(0.5, "Seconds the plant holds the last thrust command; after that it levels "
                             "and descends at 95% of hover thrust (the flight controller's own failsafe); "
                             "0 = hold forever.", min=0.0),
        "imu": {
            "gyro_noise": F(0.0, "Gyro white noise std per sample (rad/s).", min=0.0),
            "accel_noise": F(0.0, "Accelerometer white noise std per sample (m/s^2).", min=0.0),
            "gyro_bias": V((0.0, 0.0, 0.0), "Constant gyro bias (rad/s, body FRD)."),
            "accel_bias": V((0.0, 0.0, 0.0), "Constant accelerometer bias (m/s^2, body FRD)."),
        },
    },
    "deck": {
        "z0": F(0.0, "Mean deck height (m, world NED z)."),
        "rate_hz": F(120.0, "Rate of rig/deck/odom (Hz).", min=1.0),
        "vertical": Key("tables", [{"amplitude": 0.1, "frequency_hz": 0.3, "phase": -math.pi / 2}],
                        "Vertical motion terms of eq 22: z_G = z0 + sum a_i cos(2 pi f_i t + phi_i).",
                        schema=TONE),
        "lateral": Key("tables", [], "Lateral motion terms (same form, along axis x or y).",
                       schema=LATERAL_TONE),
    },
    "camera": {
        "width": I(320, "Image width (px).", min=16),
        "height": I(240, "Image height (px).", min=16),
        "fov_deg": F(30.0, "Horizontal field of view (deg); the paper's aperture is 30 deg.", min=1.0,
                     max=170.0),
        "rate_hz": F(30.0, "Frame rate (Hz).", min=0.1),
        "blur_sigma": F(1.0, "Defocus blur, Gaussian sigma (px).", min=0.0),
        "noise_std": F(1.0, "Sensor noise std (grey levels).", min=0.0),
        "texture": S("", "Texture image file (tiled); empty = seeded random-contrast board."),
        "texture_scale": F(0.002, "Metres per texture pixel for a texture file.", min=1e-6),
    },
    "flow": {
        "mode": S("vision", "oracle: w from ground truth plus noise (eqs 7, 23); vision: Lucas-Kanade on "
                  "rendered or real images.", ("oracle", "vision")),
        "noise": F(0.0, "Oracle: white noise std added to each component of w (1/s).", min=0.0),
        "rate_hz": F(30.0, "Oracle: publication rate (Hz), the camera rate by default.", min=0.1),
        "n_points": I(210, "Vision: number of tracked points.", min=8),
        "aperture_deg": F(30.0, "Vision: aperture cone around the optical axis (deg).", min=1.0),
    },
    "controller": {
        "rate_hz": F(15.0, "Outer-loop rate (Hz); the experiment ran at 15 Hz.", min=0.1),
        "autostart": B(True, "Enter hover at the first step with healthy flow, without an operator command."),
        "yaw": F(0.0, "Yaw held (rad)."),
        "hover": {
            "kp": F(3.0, "k_P of eq 8 (N s).", min=1e-6),
            "ki": F(1.5, "k_I of eq 8 (N); Theorem 3.1: d_inf = d0 exp(-Delta_z / k_I).", min=1e-6),
            "integral_bound": F(3.0, "Anti-windup bound on |k_I * integral| per axis (N).", min=1e-6),
        },
        "landing": {
            "k": F(6.0, "Gain k of eq 25 (1/s); the paper's simulation uses 10.", min=1e-6),
            "omega_star": F(0.3, "Set-point omega* of eq 25 (1/s); the simulation used 0.5, the experiment 0.1.",
                            min=1e-6),
            "disturbance_bound": F(0.5, "|Delta_z|max (N) assumed in the gain condition eq 26.", min=0.0),
            "final_height": F(0.25, "Estimated height h_est (gamma h0, eq 35) below which the vertical law "
                              "hands over to the final approach, a slow descent (m), entered only while "
                              "descending (w_z > 0); 0 = never (pure eq 25).", min=0.0),
            "final_descent_fraction": F(0.06, "Final approach thrust u_z = m g (1 - this) + m final_speed_gain "
                                        "w_z h_est.", min=0.0, max=0.99),
            "final_speed_gain": F(4.0, "Final approach: gain (1/s) on the estimated descent rate w_z h_est; "
                                  "the descent settles at g final_descent_fraction / this (0.15 m/s). "
                                  "0 = open loop (a constant thrust deficit).", min=0.0),
            "delay_margin": S("auto", "Delay-margin landing: the controller measures its loop delay tau (flow age at "
                              "use, q90 over delay_margin_window, + half its period + half the frame interval), "
                              "begins the final approach above delay_margin_safety * 2 k tau / pi and scales the "
                              "lateral k_P term below the lateral margin height (docs/theory.md, T5, T12). auto: on "
                              "in real time, off in lockstep (the paper's law, as fig3 and the latency sweeps "
                              "need).", ("auto", "on", "off")),
            "delay_margin_safety": F(1.5, "Factor on the delay-margin heights.", min=1.0),
            "delay_margin_window": F(3.0, "Window (s) of the flow-age quantile of the delay margin.", min=0.1),
            "attitude_lag": F(0.07, "Lag (s) of the inner attitude loop, added to tau for the lateral margin "
                              "height 2 k_P tau_lat / (pi m).", min=0.0),
        },
        "limits": {
            "max_thrust": F(18.0, "Maximum |u| (N).", min=1e-3),
            "min_thrust_z": F(1.0, "Minimum u_z (N).", min=0.0),
            "max_tilt_deg": F(30.0, "Maximum tilt of u from the vertical (deg).", min=0.1, max=89.0),
        },
        "failsafe": {
            "stale_periods": I(5, "Flow silent for more than this many controller periods triggers failsafe.",
                               min=1),
            "min_quality": F(0.2, "Flow quality below this triggers failsafe.", min=0.0, max=1.0),
            "max_age": F(0.5, "Flow whose exposure stamp is older than this (s) triggers failsafe, even when "
                         "samples keep arriving (an estimator running behind); 0 = off. Raise it for experiments "
                         "that inject more flow latency than this.", min=0.0),
            "behaviour": S("land", "land: closed loop on the IMU velocity estimate, hold height for hold_time, "
                           "then descend at descent_speed (slow_speed below slow_height), lateral velocity "
                           "held at 0 (PX4's Land failsafe); descend: open loop u_z = m g (1 - descent_fraction), "
                           "lateral command held (hits the deck at 1-1.6 m/s); hold: hold the last command; "
                           "climb: u_z = m g (1 + climb_fraction).", ("land", "descend", "hold", "climb")),
            "hold_time": F(1.0, "land: seconds the height is held before the descent (a short gap ends where it "
                           "began).", min=0.0),
            "descent_speed": F(0.2, "land: descent speed (m/s, over the inertial frame less the deck's mean "
                               "motion).", min=1e-3),
            "slow_speed": F(0.08, "land: descent speed once the estimated height (eq 34 carried through the gap) "
                            "is below slow_height (m/s); touchdown relative to the deck is about this plus "
                            "the deck's speed (0.08 + 0.19 m/s at the default sea state's peak: under 0.3).",
                            min=1e-3),
            "slow_height": F(0.6, "land: estimated height below which the descent slows to slow_speed (m).",
                             min=0.0),
            "ramp": F(0.5, "land: the descent speed is taken up at most this fast (m/s^2).", min=1e-3),
            "speed_gain": F(2.5, "land: K_v of the velocity loop u = Delta + m g e3 + m (K_v e + K_i int e) "
                            "(1/s).", min=1e-3),
            "speed_integral_gain": F(1.5, "land: K_i of the velocity loop (1/s^2); 0 = none.", min=0.0),
            "descent_fraction": F(0.05, "descend: thrust deficit fraction.", min=0.0, max=0.99),
            "climb_fraction": F(0.05, "climb: thrust excess fraction.", min=0.0, max=0.99),
            "auto_resume": B(True, "Return from failsafe to the phase it left (landing to landing, hover and "
                             "abort to hover) once resume_samples flow samples in a row are healthy and agree."),
            "resume_samples": I(3, "Consecutive healthy flow samples, each within the gate of the previous one "
                                "carried forward on the IMU, that end a failsafe (auto_resume).", min=1),
            "gate": F(0.5, "Innovation gate (1/s): a healthy flow sample further than this, on any axis, from "
                      "the flow the IMU velocity estimate predicts is dropped; its effect on u_z is at most "
                      "m k (gate + prediction error) in landing, k_P (gate + error) in hover; inf = off.",
                      min=1e-6),
            "gate_rejections": I(3, "That many gate rejections in a row are a flow problem (failsafe), so a "
                                 "real change is not locked out.", min=1),
            "imu_timeout": F(0.5, "No rig/vehicle/imu for this long (s): the velocity estimate runs on the "
                             "thrust model a = g e3 + (Delta - u) / m.", min=1e-3),
        },
        "estimator": {
            "velocity_gain": F(0.35, "L1 (1/s) of the velocity estimate (IMU + flow w h_est): low enough that "
                               "the deck's motion (0.19 m/s at 1.9 rad/s by default) is averaged out.",
                               min=1e-3),
            "bias_gain": F(0.025, "L2 (1/s^2): how fast the accelerometer bias is learnt while the flow is "
                           "healthy (from 3 / velocity_gain s after the first sample).", min=1e-6),
        },
        "abort": {
            "omega": F(0.5, "Abort climbs away with eq 25 at set-point -omega (1/s).", min=1e-6),
            "duration": F(2.0, "Climb-away duration before holding in hover (s).", min=1e-6),
        },
        "oscillation": {
            "enabled": B(False, "Self-induced oscillation detector (de Croon 2016): covariance of thrust "
                         "and divergence over a sliding window."),
            "window": F(1.0, "Detector window (s).", min=1e-3),
            "threshold": F(0.5, "|cov(u_z, w_z)| (N/s) that counts as oscillation.", min=1e-9),
            "trigger_final": B(False, "Enter the final approach when an oscillation is detected."),
        },
        "position": {
            "h0": F(0.0, "Initial height h0 for eq 34 (m); 0 = from the config (deck.z0 and the deck "
                    "motion at t = 0 minus vehicle.initial_position).", min=0.0),
        },
    },
    "scenario": {
        "land_at": F(5.0, "Time the landing phase starts (s); 0 = at once; negative = never (hover only).",),
        "stop_after_touchdown": F(1.0, "End the run this long after touchdown (s); negative = never."),
        "safe_touchdown_speed": F(0.5, "Touchdowns faster than this (m/s, vertical, relative to the deck) are "
                                  "hard landings: summary.json flags them, run.ok is false and `rig up` "
                                  "exits with status 3.", min=0.0),
        "fit_heights": Key("floats", [0.3, 0.8], "Heights [low, high] (m) between which summary.json fits "
                           "the decay rate of h during landing (eq 29 predicts alpha there when "
                           "alpha h / k is small)."),
    },
    "recorder": {
        "chunk_seconds": F(0.5, "Upper bound on the time a chunk stays open (s): a SIGKILL loses at "
                           "most this much.", min=0.01),
        "chunk_bytes": I(4_000_000, "Upper bound on the uncompressed size of a chunk (and on the payloads "
                         "held in the reorder buffer).", min=1024),
        "reorder_seconds": F(0.05, "Real time: messages are written in log-time order once the newest log "
                             "time is this far past them (lockstep: 2 x lockstep.window of sim time, so that "
                             "equal-time messages are always written in the same order).", min=0.0, max=10.0),
        "exclude": Key("strs", [LOCKSTEP_ALL], "Key expressions not recorded."),
        "compression": S("zstd", "Chunk compression.", ("zstd", "lz4", "none")),
    },
    "ground": {
        "viewer": S("none", "spawn: open a Rerun viewer; serve: gRPC + web viewer on loopback; "
                    "none: only write DIR/ground.rrd.", ("spawn", "serve", "none")),
        "grpc_port": I(9876, "serve: port of the Rerun gRPC server (spawn: port of the spawned viewer).",
                       min=1, max=65535),
        "web_port": I(9090, "serve: port of the Rerun web viewer (http://127.0.0.1:PORT).", min=1, max=65535),
        "image_rate_hz": F(10.0, "Camera images logged per second of sim time at most (subsampled).", min=0.1),
        "pose_rate_hz": F(30.0, "Odometry (poses, h, deck height) logged per second of sim time at most.",
                          min=0.1),
    },
    "mavlink": {
        "connect": S("", "MAVLink connection of `rig adapter mavlink` (mavutil syntax: udpin:0.0.0.0:14540, "
                     "udpout:HOST:PORT, tcp:HOST:PORT, /dev/ttyACM0,921600); --connect overrides it."),
        "role": S("onboard", "onboard: a companion computer (MAV_TYPE_ONBOARD_CONTROLLER, component 191 of the "
                  "vehicle's system); gcs: a ground station (MAV_TYPE_GCS, system 255, component 190).",
                  ("onboard", "gcs")),
        "system_id": I(0, "MAVLink system id of the bridge; 0 = 1 (onboard) or 255 (gcs).", min=0, max=255),
        "component_id": I(0, "MAVLink component id of the bridge; 0 = 191 (onboard) or 190 (gcs).", min=0,
                          max=255),
        "max_thrust": F(0.0, "Thrust (N) that SET_ATTITUDE_TARGET.thrust = 1 stands for (linear thrust "
                        "model); 0 = vehicle.thrust_max. With PX4: m g / MPC_THR_HOVER.", min=0.0),
        "yaw": S("hold", "Yaw of the attitude set-point: hold = the vehicle's heading when the bridge starts "
                 "streaming; setpoint = the controller's yaw (controller.yaw, world NED = the autopilot's NED).",
                 ("hold", "setpoint")),
        "request_offboard": B(False, "Switch the autopilot to offboard (MAV_CMD_DO_SET_MODE) once the set-point "
                              "stream has run offboard_prime seconds; false = the pilot switches."),
        "arm": B(False, "Arm the vehicle (MAV_CMD_COMPONENT_ARM_DISARM) before requesting offboard; false = "
                 "the pilot arms."),
        "offboard_prime": F(1.5, "Seconds of set-point stream (> 2 Hz) before offboard is requested (PX4 "
                            "needs more than 1 s).", min=0.0),
        "heartbeat_timeout": F(1.5, "Seconds without an autopilot HEARTBEAT after which the bridge stops "
                               "commanding.", min=0.1),
        "setpoint_timeout": F(0.5, "A controller command older than this is never forwarded (PX4 then leaves "
                              "offboard by its own COM_OF_LOSS_T).", min=0.01),
        "imu_rate_hz": F(200.0, "Requested HIGHRES_IMU rate (SET_MESSAGE_INTERVAL).", min=0.0),
        "attitude_rate_hz": F(100.0, "Requested ATTITUDE_QUATERNION rate.", min=0.0),
        "flow_rate_hz": F(30.0, "Requested OPTICAL_FLOW_RAD rate.", min=0.0),
        "distance_rate_hz": F(30.0, "Requested DISTANCE_SENSOR rate.", min=0.0),
        "range_window": F(0.2, "Window (s) of the least-squares fit of the height rate from the range "
                        "readings (vertical flow w_z = -hdot/h).", min=0.02),
        "flow_yaw_deg": F(0.0, "Mounting yaw of the flow sensor about body z (deg; PX4 SENS_FLOW_ROT).",),
        "min_flow_quality": I(1, "OPTICAL_FLOW_RAD quality (0..255) below which the sample is published as "
                              "STATUS_FAILED.", min=0, max=255),
    },
    "validation": {
        "future_tolerance": F(0.5, "A message stamped later than the subscriber's clock plus this (s) is rejected "
                              "(future-stamp).", min=0.0),
        "quaternion_tolerance": F(0.01, "Largest | |q| - 1 | of a quaternion that is accepted (not-unit).",
                                  min=0.0),
        "max_position": F(1e4, "Largest |coordinate| of a position (m), and of a contact height.", min=0.0),
        "max_speed": F(100.0, "Largest speed in odometry, contact and deck bounds (m/s).", min=0.0),
        "max_rate": F(100.0, "Largest angular rate (rad/s) in odometry and IMU.", min=0.0),
        "max_accel": F(1000.0, "Largest IMU specific force (m/s^2).", min=0.0),
        "max_flow": F(100.0, "Largest |component| of the optical flow w (1/s).", min=0.0),
        "thrust_margin": F(1.5, "Thrust commands above this times max(vehicle.thrust_max, "
                           "controller.limits.max_thrust) are rejected (out-of-range).", min=1.0),
        "max_deck_accel": F(100.0, "Largest deck acceleration bound in DeckInfo (m/s^2).", min=0.0),
        "min_contact_height": F(-0.1, "Smallest contact height h accepted (m).",),
        "max_image_side": I(8192, "Largest image width or height (px).", min=1),
        "max_tracks": I(100000, "Largest number of flow tracks in one message.", min=0),
        "duplicates": B(True, "Real time: drop a message whose (publisher, seq, publication time) was already "
                        "delivered on the topic (counted as duplicate)."),
        "stats_rate_hz": F(1.0, "Rate of each service's input counters (rig_msgs/InputStats) on "
                           "rig/diagnostics; 0 = not published.", min=0.0),
        "known_rate_hz": F(2000.0, "Real time: payloads per second decoded and validated for a publisher that is "
                           "not the topic's own but has been sending valid messages (rig/runtime/admission.py); the "
                           "rest wait in its queue.", min=0.1),
        "untrusted_rate_hz": F(200.0, "Real time: the same for a publisher without such a record (a peer sending "
                               "garbage costs at most this much decoding per second; one valid message makes "
                               "it known).", min=0.1),
        "untrusted_total_hz": F(400.0, "Real time: the same budget for all untrusted publishers of a node "
                                "together (bench/flood.py: at 2000/s the decoding of a flood's queued payloads "
                                "delayed the genuine stream 5-10 ms at p99, at 400/s 1.3 ms).", min=0.1),
        "untrusted_queue": I(64, "Real time: payloads queued per publisher and topic for the budgets above; the "
                             "newest win, the oldest is dropped and counted as flood.", min=1),
        "untrusted_bytes": I(8_000_000, "Real time: payload bytes queued for those budgets in one node, all "
                             "publishers together (the oldest of the publisher that overflows are dropped).",
                             min=1024),
        "foreign_hold": F(1.0, "Real time: while the topic's own publisher delivered within this many seconds, "
                          "a valid message of another publisher on it is refused (foreign).", min=0.0),
    },
    "replay": {
        "file": S("", "MCAP recording the replay service re-publishes (set by `rig replay`); empty = no "
                  "replay service."),
        "topics": Key("strs", [], "Topics the replay service re-publishes (set by `rig replay`)."),
        "skip_source": S("", "Messages of shared topics (rig/events, ...) whose source field names this "
                         "service are not re-published (the service replaced by `rig replay --replace`)."),
        "origin_ns": I(0, "Recorded time (ns) replayed at scenario time 0 (the recorded run.epoch_ns).", min=0),
        "speed": F(1.0, "Real time: replay speed factor (lockstep replays at sim time, as fast as it goes).",
                   min=1e-3),
    },
}


def _with_declared_sections(schema: dict[str, Any]) -> dict[str, Any]:
    """The rig's sections plus the ones registered services declare (ServiceInterface.config_schema)."""
    for name in SERVICES:
        for section, keys in interface(name).config_schema.items():
            if section in schema:
                raise ValueError(f"{name} declares config section {section!r}, which already exists")
            schema[section] = dict(keys)
    return schema


SCHEMA = _with_declared_sections(SCHEMA)
