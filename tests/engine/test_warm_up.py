"""The engine's warm-up (``engine.warm_up``): warming while kernels compile, the estimate of
the time left, one report at full speed, and a cap on how long a hung compile counts."""

from __future__ import annotations

import time

from ngm_service.engine.warm_up import WarmUp


class Compiles:
    """The mapper's side of the warm-up protocol: the kernels still compiling."""

    def __init__(self, *names: str) -> None:
        self.names = list(names)

    def warming_kernels(self) -> list[str]:
        return list(self.names)


def test_warming_until_the_last_kernel_is_in_then_one_report() -> None:
    compiles = Compiles("numba query kernels", "training losses (torch.compile)")
    done: list[float] = []
    warm = WarmUp(compiles, max_s=300.0, expected_s=60.0, on_done=done.append)
    st = warm.state()
    assert st.warming and st.kernels == tuple(compiles.names)
    assert st.s_left is not None and 59.0 < st.s_left <= 60.0
    warm.poll()
    assert done == []
    compiles.names = []
    warm.poll()
    warm.poll()
    assert len(done) == 1 and 0.0 <= done[0] < 5.0
    assert not warm.state().warming
    compiles.names = ["late"]  # a compile started later (a new shape) is not a warm-up
    assert not warm.state().warming


def test_time_left_unknown_without_a_record_or_past_it() -> None:
    assert WarmUp(Compiles("k"), max_s=300.0).state().s_left is None
    warm = WarmUp(Compiles("k"), max_s=300.0, expected_s=0.01)
    time.sleep(0.02)
    st = warm.state()
    assert st.warming and st.s_left is None


def test_a_hung_compile_stops_counting_after_max_s_and_is_not_recorded() -> None:
    done: list[float] = []
    warm = WarmUp(Compiles("hung"), max_s=0.01, on_done=done.append)
    time.sleep(0.02)
    assert not warm.state().warming
    warm.poll()
    assert done == [], "a capped warm-up is no estimate for the next start"


def test_a_failing_record_does_not_raise() -> None:
    def broken(_s: float) -> None:
        raise OSError("read-only cache")

    warm = WarmUp(Compiles(), max_s=300.0, on_done=broken)
    warm.poll()  # logged, not raised
    assert warm.done_after_s is not None


def test_anything_without_the_protocol_is_never_warming() -> None:
    assert not WarmUp(object(), max_s=300.0).state().warming
