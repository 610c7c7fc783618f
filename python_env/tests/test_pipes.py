"""The worker raises its pipes' kernel buffers, and leaves anything that is not a pipe alone."""

import fcntl
import os
import tempfile

from triage_worker.__main__ import grow_pipes


def test_pipes_grow_to_the_requested_size_or_the_system_limit():
    with open("/proc/sys/fs/pipe-max-size") as f:
        limit = int(f.read())
    r, w = os.pipe()
    try:
        before = fcntl.fcntl(w, fcntl.F_GETPIPE_SZ)
        with os.fdopen(r, "rb", closefd=False) as rs, os.fdopen(w, "wb", closefd=False) as ws:
            grow_pipes(rs, ws, size=1 << 20)
        after = fcntl.fcntl(w, fcntl.F_GETPIPE_SZ)
        assert after == min(1 << 20, limit), (before, after, limit)
        assert after >= before
    finally:
        os.close(r)
        os.close(w)


def test_a_regular_file_is_left_alone():
    with tempfile.TemporaryFile() as f:
        grow_pipes(f)  # no error: F_SETPIPE_SZ does not apply to files
        f.write(b"still writable")
