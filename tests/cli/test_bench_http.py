"""The HTTP bench's readings: wrk's latencies and the server's mean batch."""

from __future__ import annotations

import pytest

from dsse.bench_http import _mean_batch, _wrk_ms


@pytest.mark.parametrize(("text", "ms"), [
    ("812.00us", 0.812), ("4.52ms", 4.52), ("1.20s", 1200.0),
])
def test_wrk_latencies_in_ms(text: str, ms: float) -> None:
    assert _wrk_ms(text) == pytest.approx(ms)


def test_wrk_latency_of_another_form_is_refused() -> None:
    with pytest.raises(ValueError, match="wrk latency"):
        _wrk_ms("4.52 ms")


@pytest.mark.parametrize(("text", "mean"), [
    ('dsse_p2n2_batched_inferences_total{feeder="ieee123"} 4.0\n'
     'dsse_p2n2_batched_rows_total{feeder="ieee123"} 30.0\n', 7.5),
    ('dsse_p2n2_batched_inferences_total{feeder="other"} 4.0\n'
     'dsse_p2n2_batched_rows_total{feeder="other"} 30.0\n', None),  # not the bench's feeder
    ("", None),
])
def test_mean_batch_from_metrics(text: str, mean: float | None) -> None:
    assert _mean_batch(text) == mean

