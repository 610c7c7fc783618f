"""The few CUDA driver calls that let the MJX worker share device memory with the host's
Vulkan buffers (the `device` transport), through ctypes: no CUDA toolkit or Python package
beyond the driver's own libcuda.

The host exports a Vulkan allocation as an opaque file descriptor; `Driver.import_fd` maps it
into the CUDA context that JAX uses (the device's primary context), and `copy` moves bytes
between it and JAX's own arrays on the card, so that the observation and the actions never
cross to host memory.
"""

import ctypes
from ctypes import byref, c_int, c_uint, c_ulonglong, c_void_p

# cudaExternalMemoryHandleType: an opaque POSIX file descriptor (what vkGetMemoryFdKHR gives
# for VK_EXTERNAL_MEMORY_HANDLE_TYPE_OPAQUE_FD_BIT)
HANDLE_OPAQUE_FD = 1
# the allocation is a dedicated one (VkMemoryDedicatedAllocateInfo)
DEDICATED = 1


class CudaError(RuntimeError):
    """A CUDA driver call failed, or there is no CUDA driver."""


class _HandleDesc(ctypes.Structure):
    class _Handle(ctypes.Union):
        class _Win32(ctypes.Structure):
            _fields_ = [("handle", c_void_p), ("name", c_void_p)]

        _fields_ = [("fd", c_int), ("win32", _Win32), ("nvSciBufObject", c_void_p)]

    _fields_ = [("type", c_int), ("handle", _Handle), ("size", c_ulonglong), ("flags", c_uint), ("reserved", c_uint * 16)]


class _BufferDesc(ctypes.Structure):
    _fields_ = [("offset", c_ulonglong), ("size", c_ulonglong), ("flags", c_uint), ("reserved", c_uint * 16)]


class Driver:
    """libcuda, initialised, with device `ordinal`'s primary context current on this thread
    (the context JAX's arrays live in)."""

    def __init__(self, ordinal=0):
        try:
            self.lib = ctypes.CDLL("libcuda.so.1")
        except OSError as e:
            raise CudaError(f"no CUDA driver here ({e}): the device transport needs an NVIDIA GPU; use --transport shm") from e
        self._check(self.lib.cuInit(0), "cuInit")
        self.dev = c_int()
        self._check(self.lib.cuDeviceGet(byref(self.dev), ordinal), "cuDeviceGet")
        self.ctx = c_void_p()
        self._check(self.lib.cuDevicePrimaryCtxRetain(byref(self.ctx), self.dev), "cuDevicePrimaryCtxRetain")
        self._check(self.lib.cuCtxSetCurrent(self.ctx), "cuCtxSetCurrent")

    def _check(self, rc, what):
        if rc != 0:
            name = ctypes.c_char_p()
            self.lib.cuGetErrorName(rc, byref(name))
            raise CudaError(f"{what} failed: {name.value.decode() if name.value else rc}")

    def uuid(self):
        """The device's 16-byte UUID (the Vulkan adapter's deviceUUID on the same card)."""
        buf = (ctypes.c_ubyte * 16)()
        self._check(self.lib.cuDeviceGetUuid(buf, self.dev), "cuDeviceGetUuid")
        return bytes(buf)

    def import_fd(self, fd, size):
        """Maps `size` bytes of a dedicated Vulkan allocation exported as an opaque fd; returns
        (device pointer, handle for `release`). The driver owns the fd once this succeeds."""
        desc = _HandleDesc(type=HANDLE_OPAQUE_FD, size=size, flags=DEDICATED)
        desc.handle.fd = fd
        ext = c_void_p()
        self._check(self.lib.cuImportExternalMemory(byref(ext), byref(desc)), "cuImportExternalMemory")
        ptr = c_ulonglong()
        rc = self.lib.cuExternalMemoryGetMappedBuffer(byref(ptr), ext, byref(_BufferDesc(offset=0, size=size)))
        if rc != 0:
            self.lib.cuDestroyExternalMemory(ext)
            self._check(rc, "cuExternalMemoryGetMappedBuffer")
        return ptr.value, ext

    def release(self, ptr, ext):
        self.lib.cuMemFree_v2(c_ulonglong(ptr))
        self.lib.cuDestroyExternalMemory(ext)

    def alloc(self, size):
        """Plain device memory (for benchmarks standing in for an imported buffer)."""
        ptr = c_ulonglong()
        self._check(self.lib.cuMemAlloc_v2(byref(ptr), c_ulonglong(size)), "cuMemAlloc")
        return ptr.value

    def free(self, ptr):
        self.lib.cuMemFree_v2(c_ulonglong(ptr))

    def copy(self, dst, src, size):
        """Device-to-device copy of `size` bytes (queued; `sync` waits for it)."""
        self._check(self.lib.cuMemcpyDtoD_v2(c_ulonglong(dst), c_ulonglong(src), c_ulonglong(size)), "cuMemcpyDtoD")

    def copy_from_host(self, dst, array):
        """Copies a C-contiguous numpy array to device address `dst` (waits for it)."""
        self._check(self.lib.cuMemcpyHtoD_v2(c_ulonglong(dst), c_void_p(array.ctypes.data), c_ulonglong(array.nbytes)), "cuMemcpyHtoD")

    def copy_to_host(self, array, src):
        """Fills a C-contiguous numpy array from device address `src` (waits for it)."""
        self._check(self.lib.cuMemcpyDtoH_v2(c_void_p(array.ctypes.data), c_ulonglong(src), c_ulonglong(array.nbytes)), "cuMemcpyDtoH")

    def sync(self):
        self._check(self.lib.cuCtxSynchronize(), "cuCtxSynchronize")


def device_pointer(array):
    """The address of a single-device JAX array's buffer on the card (after it is ready)."""
    array.block_until_ready()
    return array.unsafe_buffer_pointer()


class SharedBuffers:
    """The device transport's two buffers, mapped from the host's descriptors: observation rows
    `[o (obs_dim), cube height]` and actions, float32, for up to `capacity` environments."""

    def __init__(self, driver, obs, act, capacity, obs_dim, act_dim):
        (obs_fd, obs_bytes), (act_fd, act_bytes) = obs, act
        need = (capacity * (obs_dim + 1) * 4, capacity * act_dim * 4)
        if obs_bytes < need[0] or act_bytes < need[1]:
            raise CudaError(f"the host's shared buffers hold {obs_bytes} and {act_bytes} bytes, fewer than {capacity} environments need ({need[0]} and {need[1]})")
        self.drv, self.capacity = driver, capacity
        self.obs_ptr, self._obs_ext = driver.import_fd(obs_fd, obs_bytes)
        self.act_ptr, self._act_ext = driver.import_fd(act_fd, act_bytes)

    @classmethod
    def allocated(cls, driver, capacity, obs_dim, act_dim):
        """Plain device memory in place of the host's buffers (tests and benchmarks)."""
        self = cls.__new__(cls)
        self.drv, self.capacity = driver, capacity
        self.obs_ptr, self._obs_ext = driver.alloc(capacity * (obs_dim + 1) * 4), None
        self.act_ptr, self._act_ext = driver.alloc(capacity * act_dim * 4), None
        return self

    def check(self, n):
        if n > self.capacity:
            raise ValueError(f"{n} environments, but the shared buffers hold {self.capacity} (the host's capacity)")

    def write_obs(self, rows):
        """Host rows (the reset's) into the observation buffer."""
        self.check(rows.shape[0])
        self.drv.copy_from_host(self.obs_ptr, rows)

    def write_obs_from(self, packed):
        """A JAX array of rows into the observation buffer, once it is computed; waits for the copy."""
        self.check(packed.shape[0])
        self.drv.copy(self.obs_ptr, device_pointer(packed), packed.nbytes)
        self.drv.sync()

    def read_actions(self, into):
        """The host's actions into the JAX array `into` (float32, `n x act_dim`), in place on the
        card (the array was made for this and nothing else holds it), which it returns; waits
        for the copy."""
        self.check(into.shape[0])
        self.drv.copy(device_pointer(into), self.act_ptr, into.nbytes)
        self.drv.sync()
        return into


def parse_buffers(spec):
    """`FD:BYTES,FD:BYTES` (observations, actions) as two (fd, bytes) pairs."""
    try:
        pairs = [tuple(int(v) for v in part.split(":")) for part in spec.split(",")]
        if len(pairs) != 2 or any(len(p) != 2 or p[0] < 0 or p[1] <= 0 for p in pairs):
            raise ValueError
    except ValueError:
        raise ValueError(f"--device-buffers wants FD:BYTES,FD:BYTES (observations, actions), not {spec!r}") from None
    return pairs[0], pairs[1]
