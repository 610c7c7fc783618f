"""TRIAGE simulation worker: the Franka lift-cube task on MuJoCo (mujoco.batch) or MJX.

The worker only does physics and observation assembly; every decision of the method lives in
the Rust host, which drives this process over the binary protocol in `protocol.py`.
"""

PROTOCOL_VERSION = 4
