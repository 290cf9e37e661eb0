import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from voronav.world.channel import Channel, make_channels
from voronav.world.scenario import ChannelSpec


def _channel(delay=0.0, jitter=0.0, loss=0.0, seed=0):
    return Channel(ChannelSpec(delay_ms=delay, jitter_ms=jitter, loss=loss), 0.1, np.random.default_rng(seed))


def test_zero_delay_delivers_next_tick_in_order():
    ch = _channel()
    for i in range(3):
        assert ch.send(5, 1, i)
    assert ch.deliver(5) == []
    assert ch.deliver(6) == [(1, 0), (1, 1), (1, 2)]
    assert ch.stats.sent == 3 and ch.stats.delivered == 3 and ch.pending() == 0


def test_delay_in_ticks_and_jitter_bounds():
    ch = _channel(delay=200.0)
    ch.send(0, 1, "a")
    assert ch.deliver(2) == [] and ch.deliver(3) == [(1, "a")]  # 1 structural tick + 2 ticks of delay
    ch = _channel(delay=300.0, jitter=100.0, seed=3)
    for k in range(400):
        ch.send(0, 1, k)
    due = {}
    for tick in range(0, 10):
        for _, m in ch.deliver(tick):
            due[m] = tick
    assert set(due.values()) <= {3, 4, 5} and len(set(due.values())) == 3  # 200..400 ms -> 2..4 ticks + 1


def test_loss():
    everything = _channel(loss=1.0)
    assert not any(everything.send(0, 1, i) for i in range(50))
    assert everything.deliver(10) == [] and everything.stats.dropped == 50
    some = _channel(loss=0.3, seed=1)
    kept = sum(some.send(0, 1, i) for i in range(2000))
    assert 1250 < kept < 1550


def test_seeded_channels_are_deterministic():
    def draw(seed):
        b, r = make_channels(ChannelSpec(100.0, 80.0, 0.2), ChannelSpec(50.0, 0.0, 0.1), 0.1, seed)
        out = []
        for k in range(50):
            b.send(k, k % 3, k)
            r.send(k, -1, k)
            out.append((b.deliver(k), r.deliver(k)))
        return out
    assert draw(7) == draw(7)
    assert draw(7) != draw(8)


class _HeapChannel:
    """The channel as it was: every delivery through one heap of (due tick, send counter)."""

    def __init__(self, spec, dt, rng):
        import heapq
        self.heapq, self.ch, self.q, self.n = heapq, Channel(spec, dt, rng), [], 0

    def send(self, tick, receiver, message):
        self.ch.stats.sent += 1
        if self.ch.spec.loss > 0 and float(self.ch.rng.random()) < self.ch.spec.loss:
            return False
        self.heapq.heappush(self.q, (tick + 1 + self.ch.delay_ticks(), self.n, receiver, message))
        self.n += 1
        return True

    def deliver(self, tick):
        out = []
        while self.q and self.q[0][0] <= tick:
            out.append(self.heapq.heappop(self.q)[2:])
        return out


@settings(max_examples=60, deadline=None)
@given(delay=st.sampled_from([0.0, 100.0, 250.0, 1000.0]), jitter=st.sampled_from([0.0, 0.0, 60.0]),
       loss=st.sampled_from([0.0, 0.3]), seed=st.integers(0, 99),
       ops=st.lists(st.tuples(st.integers(0, 3), st.integers(0, 4)), min_size=1, max_size=60))
def test_the_channel_delivers_what_one_heap_would(delay, jitter, loss, seed, ops):
    """Without jitter the channel queues in send order instead of a heap: the same deliveries, in the same order,
    with the same draws, as the heap of (due tick, send order), even when a send's tick goes back."""
    spec = ChannelSpec(delay_ms=delay, jitter_ms=jitter, loss=loss)
    got, want = Channel(spec, 0.1, np.random.default_rng(seed)), _HeapChannel(spec, 0.1, np.random.default_rng(seed))
    tick, n = 0, 0
    for step, sends in ops:
        tick = max(0, tick + step - 1)  # now and then a tick back
        for _ in range(sends):
            assert got.send(tick, n % 3, n) == want.send(tick, n % 3, n)
            n += 1
        assert got.deliver(tick) == [tuple(x) for x in want.deliver(tick)]
    assert got.deliver(tick + 100) == [tuple(x) for x in want.deliver(tick + 100)]
