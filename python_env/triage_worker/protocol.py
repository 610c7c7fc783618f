"""Length-prefixed binary frames between the Rust host and this worker.

A frame is `u32 length (little-endian) | u8 kind | payload`, the length counting the kind byte
and the payload. Arrays travel as raw little-endian float32. Kinds:

host -> worker: RESET (u32 n, u64 seed, u64[n] episode index, then per environment f32[5]:
                       the cube's mass and friction scales, the gravity scale, the arm's
                       actuator gain scale, the start's range scale),
                STEP (u32 n, f32[n*act] actions), CLOSE,
                STEP_SHM (u32 n; the actions are in the shared file),
                STEP_DEV (u32 n; the actions are in the host's GPU buffer).
worker -> host: HELLO (UTF-8 JSON handshake), OBS (u32 n, u32 step, f32 physics seconds,
                f32[n*obs] observations, f32[n] cube height, f32[n] flags: 1 success, 4 the
                cube thrown by the solver (task.exploded)), BYE,
                ERROR (UTF-8 message),
                OBS_SHM (the OBS header only; the arrays are in the shared file),
                OBS_DEV (the OBS header, then f32[n] flags: 1 success, 2 valid, 4 thrown, then
                f32[n] cube heights; the observation rows are in the host's GPU buffer).

With `--shm PATH` (the `shm` transport) the host's file at PATH holds, as float32, the
`n x act` actions, then the `n x obs` observations, `n` heights and `n` OBS flags; the host
sizes it before each RESET, and each side touches it only between the frames that hand it over.

With `--device-buffers` (the `device` transport, MJX only) the host's two Vulkan buffers on the
same card hold `n x (obs + 1)` observation rows with the cube height and `n x act` actions;
the worker maps them through CUDA (cuda_interop). RESET's reply is a whole OBS frame and its
observation is written to the buffer too.
"""

import json
import struct

import numpy as np

RESET, STEP, CLOSE, STEP_SHM, STEP_DEV = 0x01, 0x02, 0x03, 0x04, 0x05
HELLO, OBS, BYE, ERROR, OBS_SHM, OBS_DEV = 0x10, 0x11, 0x12, 0x1F, 0x13, 0x14
MAX_FRAME = 1 << 30


class ProtocolError(Exception):
    pass


def read_exact(stream, n):
    buf = bytearray()
    while len(buf) < n:
        chunk = stream.read(n - len(buf))
        if not chunk:
            return None if not buf else bytes(buf)
        buf.extend(chunk)
    return bytes(buf)


def read_frame(stream):
    """(kind, payload), or None at a clean end of stream."""
    head = read_exact(stream, 4)
    if head is None:
        return None
    if len(head) < 4:
        raise ProtocolError("truncated frame header")
    (length,) = struct.unpack("<I", head)
    if length < 1 or length > MAX_FRAME:
        raise ProtocolError(f"frame length {length} out of range")
    body = read_exact(stream, length)
    if body is None or len(body) < length:
        raise ProtocolError(f"truncated frame: expected {length} bytes")
    return body[0], body[1:]


def write_frame(stream, kind, *parts):
    """One frame whose payload is the concatenation of `parts` (bytes or C-contiguous arrays),
    written piece by piece without joining them first."""
    views = [memoryview(p).cast("B") for p in parts]
    stream.write(struct.pack("<IB", sum(v.nbytes for v in views) + 1, kind))
    for v in views:
        stream.write(v)
    stream.flush()


def hello(stream, info):
    write_frame(stream, HELLO, json.dumps(info).encode())


def error(stream, message):
    write_frame(stream, ERROR, message.encode("utf-8", "replace"))


# the per-environment parameters of a RESET frame, in order
RESET_PARAMS = ("mass", "friction", "gravity", "gain", "init")


def parse_reset(payload):
    """(n, seed, episode indices, parameters) of a RESET frame; the parameters a dict of
    RESET_PARAMS to float64 arrays of n."""
    if len(payload) < 12:
        raise ProtocolError("RESET payload shorter than its header")
    n, seed = struct.unpack_from("<IQ", payload)
    k = len(RESET_PARAMS)
    want = 12 + 8 * n + 4 * k * n
    if len(payload) != want:
        raise ProtocolError(f"RESET for {n} environments needs {want} bytes, got {len(payload)}")
    episodes = np.frombuffer(payload, dtype="<u8", count=n, offset=12)
    params = np.frombuffer(payload, dtype="<f4", offset=12 + 8 * n).reshape(n, k).astype(np.float64)
    return n, seed, episodes, {name: params[:, i] for i, name in enumerate(RESET_PARAMS)}


def parse_step(payload, act_dim):
    if len(payload) < 4:
        raise ProtocolError("STEP payload shorter than its header")
    (n,) = struct.unpack_from("<I", payload)
    want = 4 + 4 * n * act_dim
    if len(payload) != want:
        raise ProtocolError(f"STEP for {n} environments needs {want} bytes, got {len(payload)}")
    return np.frombuffer(payload, dtype="<f4", offset=4).reshape(n, act_dim)


def obs_flags(success, thrown):
    """OBS's per-environment flags: 1 where the episode succeeded, 4 where the cube was thrown
    this step."""
    return np.asarray(success, np.float32) + 4.0 * np.asarray(thrown, np.float32)


def obs_frame(stream, step, seconds, obs, height, flags, shared=None):
    """An OBS frame, or with `shared` (a SharedArrays) the arrays written there and an OBS_SHM
    frame with the header."""
    n = obs.shape[0]
    head = struct.pack("<IIf", n, step, seconds)
    if shared is not None:
        _, o, h, s = shared.views(n)
        np.copyto(o, obs, casting="same_kind")
        np.copyto(h, height, casting="same_kind")
        np.copyto(s, flags, casting="unsafe")
        write_frame(stream, OBS_SHM, head)
        return
    f4 = lambda a: np.ascontiguousarray(a, dtype="<f4")
    write_frame(stream, OBS, head, f4(obs), f4(height), f4(flags))


class SharedArrays:
    """The `shm` transport's file, mapped again at each RESET (the host may have grown it)."""

    def __init__(self, path, obs_dim, act_dim):
        self.path, self.obs_dim, self.act_dim = path, obs_dim, act_dim
        self.buf = None

    def remap(self):
        self.buf = None
        try:
            self.buf = np.memmap(self.path, dtype="<f4", mode="r+")
        except (OSError, ValueError) as e:
            raise ProtocolError(
                f"could not map the host's shared file {self.path} ({e}); "
                "run the host with --transport pipe to send the arrays through the pipes"
            ) from e

    def views(self, n):
        """(actions, observations, heights, OBS flags) for `n` environments."""
        a, o = n * self.act_dim, n * (self.act_dim + self.obs_dim)
        if self.buf is None or self.buf.size < o + 2 * n:
            raise ProtocolError(
                f"shared file {self.path} holds {0 if self.buf is None else self.buf.size} floats, "
                f"fewer than the {o + 2 * n} of {n} environments (the host sizes it before RESET)"
            )
        b = self.buf
        return (b[:a].reshape(n, self.act_dim), b[a:o].reshape(n, self.obs_dim), b[o:o + n], b[o + n:o + 2 * n])


def parse_step_shm(payload, shared):
    if len(payload) != 4:
        raise ProtocolError(f"STEP_SHM payload is {len(payload)} bytes, not 4")
    if shared is None:
        raise ProtocolError("STEP_SHM, but this worker was started without --shm")
    (n,) = struct.unpack_from("<I", payload)
    return np.array(shared.views(n)[0])


def parse_step_dev(payload):
    if len(payload) != 4:
        raise ProtocolError(f"STEP_DEV payload is {len(payload)} bytes, not 4")
    return struct.unpack_from("<I", payload)[0]
