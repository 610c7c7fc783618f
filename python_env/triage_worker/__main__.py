"""Serve the Rust host over stdin/stdout: `python -m triage_worker --backend mujoco|mjx`."""

import argparse
import os
import sys
import traceback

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


def main(argv=None):
    ap = argparse.ArgumentParser(prog="triage_worker", description=__doc__)
    ap.add_argument("--backend", default="mujoco", choices=sorted(backends.BACKENDS))
    ap.add_argument("--threads", type=int, default=0, help="mujoco thread pool size (0: all cores)")
    ap.add_argument("--shm", default=None, help="the host's shared file for the arrays (the shm transport)")
    args = ap.parse_args(argv)
    out = sys.stdout.buffer
    inp = sys.stdin.buffer
    sys.stdout = sys.stderr  # nothing but frames on the channel
    grow_pipes(out, inp)
    try:
        phys = backends.make(args.backend, args.threads)
    except Exception as e:  # noqa: BLE001 - reported to the host
        protocol.error(out, f"could not start the {args.backend} backend: {e!r}")
        return 2
    shared = None if args.shm is None else protocol.SharedArrays(args.shm, task.OBS_DIM, task.ACT_DIM)
    info = task.handshake(args.backend, args.threads or os.cpu_count(), "pipe" if shared is None else "shm")
    protocol.hello(out, info)
    print(f"triage_worker: ready, backend {args.backend}, pid {os.getpid()}", file=sys.stderr, flush=True)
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
                n, seed, mass, fric = protocol.parse_reset(payload)
                if shared is not None:
                    shared.remap()
                (obs, height, success), dt = backends.timed(phys.reset, n, seed, mass, fric)
                protocol.obs_frame(out, 0, dt, obs, height, success, shared)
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
                protocol.obs_frame(out, phys.episode.step, dt, obs, height, success, shared)
            elif kind == protocol.CLOSE:
                protocol.write_frame(out, protocol.BYE)
                return 0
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
