"""The pipeline workers' body arena: span bookkeeping, and the hello that hands it to a link."""

from __future__ import annotations

import random
import socket

import pytest

from puzzles_warp.server.arena import PAGE, BodyArena, receive_arena, send_no_arena


def test_spans_are_page_aligned_first_fit_and_coalesce_when_freed():
    arena = BodyArena(8 * PAGE)
    a, b, c = arena.alloc(1), arena.alloc(PAGE + 1), arena.alloc(3 * PAGE)
    assert (a, b, c) == ((0, PAGE), (PAGE, 2 * PAGE), (3 * PAGE, 3 * PAGE)) and arena.used == 6 * PAGE
    assert arena.alloc(3 * PAGE) is None  # 2 pages left
    arena.free(*a)
    arena.free(*c)
    # Free pages [0, 1) and [3, 8) (c merged with the tail): 5 fit, 6 do not until b goes back.
    assert arena.alloc(6 * PAGE) is None
    arena.free(*b)
    assert arena.used == 0 and arena.alloc(8 * PAGE) == (0, 8 * PAGE)
    arena.close()


def test_freeing_a_span_twice_or_one_never_given_is_refused():
    arena = BodyArena(4 * PAGE)
    span = arena.alloc(PAGE)
    arena.free(*span)
    for bad in (span, (PAGE // 2, PAGE), (0, 9 * PAGE), (0, 0)):
        with pytest.raises(ValueError):
            arena.free(*bad)
    assert arena.used == 0
    # Only a span exactly as given: not two neighbours at once, nor a part of one.
    a, b = arena.alloc(PAGE), arena.alloc(2 * PAGE)
    for bad in ((0, 3 * PAGE), (PAGE, PAGE), (2 * PAGE, PAGE)):
        with pytest.raises(ValueError):
            arena.free(*bad)
    assert arena.used == 3 * PAGE
    arena.free(*a)
    arena.free(*b)
    assert arena.used == 0
    arena.close()


def test_random_allocations_match_a_page_map():
    # Reference twin: a list of page owners. Every span the arena gives must be free there, and
    # a request fails only when no run of free pages is long enough.
    rng = random.Random(7)
    pages = 64
    arena = BodyArena(pages * PAGE)
    owner = [None] * pages
    live = []
    for step in range(3000):
        if live and (rng.random() < 0.45 or len(live) > 20):
            off, length = live.pop(rng.randrange(len(live)))
            arena.free(off, length)
            for p in range(off // PAGE, (off + length) // PAGE):
                owner[p] = None
        else:
            nbytes = rng.randint(1, 12 * PAGE)
            need = -(-nbytes // PAGE)
            span = arena.alloc(nbytes)
            runs = "".join("." if o is None else "x" for o in owner)
            if span is None:
                assert "." * need not in runs
                continue
            off, length = span
            assert length == need * PAGE and all(o is None for o in owner[off // PAGE:off // PAGE + need])
            assert runs.find("." * need) == off // PAGE  # first fit
            for p in range(off // PAGE, off // PAGE + need):
                owner[p] = step
            live.append(span)
        assert arena.used == sum(o is not None for o in owner) * PAGE
    arena.close()


def test_the_hello_hands_the_arena_to_the_other_end_read_only():
    arena = BodyArena(2 * PAGE)
    off, _ = arena.alloc(10)
    view = arena.view(off, 10)
    view[:] = b"0123456789"
    view.release()
    worker, http = socket.socketpair()
    with worker, http:
        arena.send(worker)
        mapped = receive_arena(http)
        assert mapped[off:off + 10] == b"0123456789" and len(mapped) == 2 * PAGE
        with pytest.raises(TypeError):
            mapped[0] = 1  # read-only
        mapped.close()
    arena.close()


def test_a_worker_without_an_arena_says_so_and_a_bad_hello_breaks_the_link():
    worker, http = socket.socketpair()
    with worker, http:
        send_no_arena(worker)
        assert receive_arena(http) is None
    worker, http = socket.socketpair()
    with worker, http:
        worker.sendall(b"GET / HTTP/1.1\r\n")
        with pytest.raises(ConnectionError):
            receive_arena(http)
    worker, http = socket.socketpair()
    with http:
        worker.close()
        with pytest.raises(ConnectionError):
            receive_arena(http)


def test_page_locking_without_a_cuda_driver_says_no():
    import warp as wp

    if wp.is_cuda_available():
        pytest.skip("a CUDA driver is present (tests/server/test_placement.py locks an arena on it)")
    arena = BodyArena(1 << 20)
    try:
        assert arena.register_cuda(0) is False and not arena.page_locked
    finally:
        arena.close()
