"""Serve the Rust host over stdin/stdout: `python -m triage_worker --backend mujoco|mjx`."""

import argparse
import os
import struct
import sys
import time
import traceback

import numpy as np

from . import backends, protocol, task


def grow_pipes(*streams, size=1 << 20):
    """Raises the kernel buffer of the pipes to the host to `size` bytes (or the system's
    limit), so that an observation frame of a few thousand environments crosses in one piece
    instead of 64 KiB at a time; anything that is not a pipe is left as it is."""
    try:
        import fcntl

        with open("/proc/sys/fs/pipe-max-size") as f:
            size = min(size, int(f.read()))
        setsz = fcntl.F_SETPIPE_SZ
    except (ImportError, OSError, ValueError, AttributeError):
        return
    for s in streams:
        try:
            fcntl.fcntl(s.fileno(), setsz, size)
        except (OSError, ValueError):
            pass


def attach_device(phys, args):
    """Maps the host's two buffers into CUDA on the same card and steps on them."""
    from . import cuda_interop

    if not args.backend.startswith("mjx"):
        raise ValueError("the device transport needs an mjx backend")
    if args.device_capacity < 1:
        raise ValueError("--device-capacity must be at least 1")
    obs, act = cuda_interop.parse_buffers(args.device_buffers)
    drv = cuda_interop.Driver()
    phys.jax.devices()  # JAX's CUDA context first: the buffers map into the one JAX uses
    if args.device_uuid is not None and drv.uuid().hex() != args.device_uuid.lower():
        raise ValueError(f"the host's buffers are on the card of UUID {args.device_uuid}, and CUDA device 0 is {drv.uuid().hex()}: give the worker that card (CUDA_VISIBLE_DEVICES)")
    phys.attach_shared(cuda_interop.SharedBuffers(drv, obs, act, args.device_capacity, task.OBS_DIM, task.ACT_DIM))


def main(argv=None):
    ap = argparse.ArgumentParser(prog="triage_worker", description=__doc__)
    ap.add_argument("--backend", default="mujoco", choices=sorted(backends.BACKENDS))
    ap.add_argument("--threads", type=int, default=0, help="mujoco thread pool size (0: all cores)")
    ap.add_argument("--action-mode", default=task.DEFAULT_ACTION_MODE, choices=task.ACTION_MODES, help="how arm actions set joint targets (the policy's manifest names it)")
    ap.add_argument("--shm", default=None, help="the host's shared file for the arrays (the shm transport)")
    ap.add_argument("--device-buffers", default=None, help="FD:BYTES,FD:BYTES: the host's Vulkan buffers for observations and actions (the device transport)")
    ap.add_argument("--device-capacity", type=int, default=0, help="environments the device transport's buffers hold")
    ap.add_argument("--device-uuid", default=None, help="the card's UUID as the host's Vulkan adapter gives it (32 hex digits)")
    args = ap.parse_args(argv)
    # nothing but frames on the channel: the frames go to a copy of the stdout descriptor, and
    # descriptor 1 itself to stderr, so that what native code prints there (Warp's kernels
    # print their solver warnings to it) cannot land between two frames
    sys.stdout.flush()
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    inp = sys.stdin.buffer
    sys.stdout = sys.stderr
    grow_pipes(out, inp)
    started = time.perf_counter()
    try:
        phys = backends.make(args.backend, args.threads, args.action_mode)
    except Exception as e:  # noqa: BLE001 - reported to the host
        protocol.error(out, f"could not start the {args.backend} backend: {e!r}")
        return 2
    # the backend's start-up by phase where it tells them (MJX), else as one
    startup = dict(getattr(phys, "startup", None) or {"backend_s": time.perf_counter() - started})
    shared = None if args.shm is None else protocol.SharedArrays(args.shm, task.OBS_DIM, task.ACT_DIM)
    transport = "pipe" if shared is None else "shm"
    if args.device_buffers is not None:
        mark = time.perf_counter()
        try:
            attach_device(phys, args)
        except Exception as e:  # noqa: BLE001 - reported to the host
            protocol.error(out, f"could not map the host's GPU buffers (device transport): {e}")
            return 2
        transport = "device"
        startup["device_map_s"] = time.perf_counter() - mark
    info = task.handshake(phys.name, args.threads or os.cpu_count(), phys.model, transport, args.action_mode)
    info["startup"] = startup
    protocol.hello(out, info)
    print(f"triage_worker: ready, backend {phys.name}, pid {os.getpid()}", file=sys.stderr, flush=True)
    while True:
        try:
            frame = protocol.read_frame(inp)
        except protocol.ProtocolError as e:
            protocol.error(out, f"protocol error: {e}")
            return 3
        if frame is None:
            return 0
        kind, payload = frame
        try:
            if kind == protocol.RESET:
                n, seed, episodes, p = protocol.parse_reset(payload)
                if shared is not None:
                    shared.remap()
                (obs, height, success), dt = backends.timed(
                    lambda: phys.reset(n, seed, p["mass"], p["friction"], episodes, gravity=p["gravity"], gain=p["gain"], init=p["init"])
                )
                protocol.obs_frame(out, 0, dt, obs, height, protocol.obs_flags(success, phys.exploded), shared)
            elif kind in (protocol.STEP, protocol.STEP_SHM):
                if kind == protocol.STEP:
                    actions = protocol.parse_step(payload, task.ACT_DIM)
                else:
                    actions = protocol.parse_step_shm(payload, shared)
                if phys.episode is None or actions.shape[0] != phys.episode.n:
                    raise protocol.ProtocolError(
                        f"STEP for {actions.shape[0]} environments, but the episode has "
                        f"{None if phys.episode is None else phys.episode.n} (send RESET first)"
                    )
                (obs, height, success), dt = backends.timed(phys.step, actions)
                protocol.obs_frame(out, phys.episode.step, dt, obs, height, protocol.obs_flags(success, phys.exploded), shared)
            elif kind == protocol.STEP_DEV:
                n = protocol.parse_step_dev(payload)
                on = getattr(phys, "shared", None) is not None
                if phys.episode is None or n != phys.episode.n or not on:
                    raise protocol.ProtocolError(
                        f"STEP_DEV for {n} environments, but the episode has "
                        f"{None if phys.episode is None else phys.episode.n} and the device transport is "
                        f"{'on' if on else 'off'} (send RESET first)"
                    )
                info, dt = backends.timed(phys.step_shared)
                protocol.write_frame(out, protocol.OBS_DEV, struct.pack("<IIf", n, phys.episode.step, dt), np.ascontiguousarray(info, dtype="<f4"))
            elif kind == protocol.CLOSE:
                protocol.write_frame(out, protocol.BYE)
                # out now, without the interpreter's teardown (JAX's and Warp's CUDA state,
                # every module: an MJX worker's exit took 0.51 s on a 2-core CPU, this 0.05 s);
                # nothing is left to write (the compilation caches are written as programs compile)
                out.flush()
                sys.stderr.flush()
                os._exit(0)
            else:
                raise protocol.ProtocolError(f"unknown frame kind 0x{kind:02x}")
        except protocol.ProtocolError as e:
            protocol.error(out, f"protocol error: {e}")
        except Exception as e:  # noqa: BLE001 - reported to the host, the worker goes on
            tb = traceback.format_exc(limit=3)
            print(tb, file=sys.stderr, flush=True)
            protocol.error(out, f"{type(e).__name__}: {e}")


if __name__ == "__main__":
    sys.exit(main())
