"""Shared memory a pipeline worker builds clip bodies in, reused from body to body.

A body written to a new file of a tmpfs costs the worker thread more than encoding it: every page
of the file is allocated, zeroed and faulted into the map on first touch (3.1 ms a body of 8 views
of 224x224 on the dev box, against 1.0 ms encoding it into memory that is already mapped). The
arena is one anonymous shared memory file (``memfd``) per worker, all of it faulted in at start.
The worker builds each body in a free span of it and answers with the span; the HTTP process,
which received the arena's descriptor when it linked (``SCM_RIGHTS``), copies the span out and
sends it back freed. A memfd is not bound by the size of ``/dev/shm`` (64 MiB in a default Docker
container) and disappears with the last process that maps it, so a dead worker leaves nothing
behind. A body that does not fit in the free spans goes to a file as before.
"""

from __future__ import annotations

import ctypes
import logging
import mmap
import os
import socket
import struct
import threading

log = logging.getLogger("puzzles_warp.server")

PAGE = mmap.PAGESIZE
HELLO = struct.Struct("<8sQ")
"""The first bytes a worker sends on a new link: magic and the arena's size (0: no arena); the
arena's descriptor travels with them."""
_MAGIC = b"pwarena1"
_CU_MEMHOSTREGISTER_PORTABLE = 0x01


class BodyArena:
    """A shared memory file cut into spans (first fit; free spans coalesce), safe to use from the
    worker thread (``alloc``) and the event loop (``free``) at once.

    Args:
        nbytes: its size, rounded up to whole pages.

    Raises:
        OSError: the memory cannot be had (the caller goes on without an arena); AttributeError
            where the platform has no memfd.
    """

    def __init__(self, nbytes: int):
        self.size = -(-int(nbytes) // PAGE) * PAGE
        self.fd = os.memfd_create("puzzles-warp-bodies", os.MFD_CLOEXEC)
        try:
            os.ftruncate(self.fd, self.size)
            # Reserve and fault in every page now, so that building a body is a plain copy.
            os.posix_fallocate(self.fd, 0, self.size)
            self.map = mmap.mmap(self.fd, self.size, flags=mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0))
        except BaseException:
            os.close(self.fd)
            raise
        self._free: list[list[int]] = [[0, self.size]]  # [offset, size], sorted by offset, never adjacent
        self._live: dict[int, int] = {}  # offset -> length of every span given out
        self._lock = threading.Lock()
        self.used = 0
        c = ctypes.c_char.from_buffer(self.map)
        self.address = ctypes.addressof(c)
        """Where the arena is mapped in this process."""
        del c  # (a live export would keep the map from closing)
        self._registered: tuple[ctypes.CDLL, int] | None = None

    @property
    def page_locked(self) -> bool:
        """Registered with a CUDA context (:meth:`register_cuda`)."""
        return self._registered is not None

    def register_cuda(self, context: int) -> bool:
        """Page-lock the arena for CUDA copies (``cuMemHostRegister``, portable to every context),
        so that a device's images can be copied straight into bodies (a DMA, no staging copy).

        Args:
            context: a CUDA context (``warp.get_device(...).context``) made current for the call.

        Returns:
            Whether it is registered now (False: no CUDA driver, or the driver refused; the
            caller copies through its own staging then).
        """
        if self._registered is not None:
            return True
        try:
            cuda = ctypes.CDLL("libcuda.so.1")
        except OSError:
            return False
        err = _in_context(cuda, context, lambda: cuda.cuMemHostRegister_v2(
            ctypes.c_void_p(self.address), ctypes.c_size_t(self.size), ctypes.c_uint(_CU_MEMHOSTREGISTER_PORTABLE)))
        if err is None:
            return False
        if err != 0:
            log.warning("the body arena (%d MiB) could not be page-locked (CUDA error %d): bodies are copied", self.size >> 20, err)
            return False
        self._registered = (cuda, int(context))
        return True

    def alloc(self, nbytes: int) -> tuple[int, int] | None:
        """A span of at least ``nbytes`` as ``(offset, length)``, or None when no free span fits."""
        need = max(PAGE, -(-int(nbytes) // PAGE) * PAGE)
        with self._lock:
            for i, (off, size) in enumerate(self._free):
                if size >= need:
                    if size == need:
                        del self._free[i]
                    else:
                        self._free[i] = [off + need, size - need]
                    self._live[off] = need
                    self.used += need
                    return off, need
        return None

    def free(self, offset: int, length: int) -> None:
        """Give a span from :meth:`alloc` back (twice, or a span it did not give, is a ValueError)."""
        offset, length = int(offset), int(length)
        with self._lock:
            if self._live.get(offset) != length:
                raise ValueError(f"span {offset}+{length} is not allocated")
            del self._live[offset]
            free = self._free
            lo, hi = 0, len(free)
            while lo < hi:  # the first free span after this one
                mid = (lo + hi) // 2
                if free[mid][0] < offset:
                    lo = mid + 1
                else:
                    hi = mid
            prev = free[lo - 1] if lo else None
            nxt = free[lo] if lo < len(free) else None
            self.used -= length
            if prev is not None and prev[0] + prev[1] == offset:
                prev[1] += length
                if nxt is not None and offset + length == nxt[0]:
                    prev[1] += nxt[1]
                    del free[lo]
            elif nxt is not None and offset + length == nxt[0]:
                nxt[0], nxt[1] = offset, nxt[1] + length
            else:
                free.insert(lo, [offset, length])

    def view(self, offset: int, nbytes: int) -> memoryview:
        """Writable view of ``nbytes`` at ``offset`` (release it before :meth:`close`)."""
        return memoryview(self.map)[offset:offset + nbytes]

    def send(self, sock: socket.socket) -> None:
        """Send the hello and the arena's descriptor on a new link (blocking; a few bytes)."""
        socket.send_fds(sock, [HELLO.pack(_MAGIC, self.size)], [self.fd])

    def close(self) -> None:
        if self._registered is not None:
            cuda, context = self._registered
            self._registered = None
            _in_context(cuda, context, lambda: cuda.cuMemHostUnregister(ctypes.c_void_p(self.address)))
        try:
            self.map.close()
        except BufferError:  # a view is still alive: the map goes when it is collected
            pass
        if self.fd >= 0:  # (closing twice is harmless)
            os.close(self.fd)
            self.fd = -1


def _in_context(cuda: ctypes.CDLL, context: int, call):
    """``call()``'s CUDA result with ``context`` current on this thread; None when it cannot be made current."""
    if cuda.cuCtxPushCurrent_v2(ctypes.c_void_p(int(context))) != 0:
        return None
    try:
        return call()
    finally:
        cuda.cuCtxPopCurrent_v2(ctypes.byref(ctypes.c_void_p()))


def send_no_arena(sock: socket.socket) -> None:
    """The hello of a worker without an arena (its bodies all go to files)."""
    sock.sendall(HELLO.pack(_MAGIC, 0))


def receive_arena(sock: socket.socket) -> mmap.mmap | None:
    """Read a worker's hello from a new link (blocking) and map its arena read-only, if it has one.

    Raises:
        ConnectionError: the peer sent something else, or closed the link.
    """
    data, fds, _, _ = socket.recv_fds(sock, HELLO.size, 1, socket.MSG_WAITALL | getattr(socket, "MSG_CMSG_CLOEXEC", 0))
    try:
        if len(data) != HELLO.size:
            raise ConnectionError("the link closed before the pipeline worker's hello")
        magic, size = HELLO.unpack(data)
        if magic != _MAGIC:
            raise ConnectionError("the pipeline worker's hello is not one")
        if not size:
            return None
        if not fds:
            raise ConnectionError("the pipeline worker's hello came without its arena")
        if os.fstat(fds[0]).st_size < size:
            raise ConnectionError("the pipeline worker's arena is smaller than its hello says")
        return mmap.mmap(fds[0], size, flags=mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0), prot=mmap.PROT_READ)
    finally:
        for fd in fds:
            os.close(fd)
