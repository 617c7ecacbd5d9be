"""When the heavy pool gives freed memory back: after enough work, not after every request."""

from service.memory import BurstTrimmer


def counting_trimmer(after_busy_s: float) -> tuple[BurstTrimmer, list[int]]:
    trims: list[int] = []
    return BurstTrimmer(after_busy_s, release=lambda: trims.append(1)), trims


def test_small_requests_share_one_trim():
    trimmer, trims = counting_trimmer(0.05)
    for _ in range(100):  # a hundred 2 ms requests, each followed by an idle moment
        trimmer.worked(0.002)
        trimmer.idle()
    # 0.2 s of work in all: one trim per 50 ms of it, not one per request.
    assert len(trims) == 4


def test_a_long_piece_of_work_trims_at_its_idle_moment():
    trimmer, trims = counting_trimmer(0.05)
    trimmer.worked(1.5)  # a roadmap build
    assert trimmer.idle() is True
    assert trims == [1]
    assert trimmer.idle() is False  # nothing ran since: nothing to give back


def test_work_without_an_idle_moment_does_not_trim():
    trimmer, trims = counting_trimmer(0.05)
    trimmer.worked(10.0)
    assert trims == []
