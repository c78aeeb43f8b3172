"""`QueryGate`: at most ``max_pending`` queries at once; the next one is refused at once with
a Retry-After of about one query's latency."""

from __future__ import annotations

import pytest

from app.exceptions import OverloadedError, ServiceUnavailableError
from app.services.admission import QueryGate


def test_the_gate_admits_up_to_its_bound_and_frees_places_on_exit():
    gate = QueryGate(2)
    with gate.slot(), gate.slot():
        assert gate.pending == 2
        with pytest.raises(OverloadedError) as refused:
            with gate.slot():
                pass
        assert isinstance(refused.value, ServiceUnavailableError)  # a 503
        assert "PANOLOC_MAX_PENDING_QUERIES=2" in refused.value.message
        assert refused.value.retry_after_s >= 1
    assert gate.pending == 0 and gate.rejected_total == 1
    with pytest.raises(RuntimeError):  # a failing query frees its place too
        with gate.slot():
            raise RuntimeError("boom")
    assert gate.pending == 0


def test_retry_after_follows_the_query_latency(monkeypatch):
    import app.services.admission as admission

    now = [100.0]
    monkeypatch.setattr(admission.time, "monotonic", lambda: now[0])
    gate = QueryGate(1)
    assert gate.retry_after_s() == 1  # nothing measured yet
    for _ in range(30):
        with gate.slot():
            now[0] += 4.2
    assert gate.retry_after_s() == 5
    with gate.slot():
        now[0] += 1000.0
    assert gate.retry_after_s() == admission.RETRY_AFTER_MAX_S


def test_a_gate_needs_room_for_one():
    with pytest.raises(ValueError):
        QueryGate(0)


def test_the_memory_budget_refuses_what_does_not_fit_beside_what_is_held():
    from app.services.admission import MIB, MemoryBudget

    budget = MemoryBudget(100 * MIB)
    gate = QueryGate(16, budget)
    with gate.reserve(60 * MIB):
        assert budget.in_flight_bytes == 60 * MIB
        with budget.reserve(40 * MIB, "view"):  # exactly full still fits
            with pytest.raises(OverloadedError) as refused:
                with gate.reserve(1):
                    pass
        assert "PANOLOC_MEMORY_BUDGET_MB" in refused.value.message
        assert "100 MB budget" in refused.value.message
        assert refused.value.retry_after_s >= 1
        with pytest.raises(OverloadedError, match="this view"):
            with budget.reserve(41 * MIB, "view"):
                pass
    assert budget.in_flight_bytes == 0 and budget.holders == 0 and budget.rejected_total == 2


def test_a_request_alone_always_fits_the_budget_and_failures_free_their_bytes():
    from app.services.admission import MemoryBudget

    budget = MemoryBudget(10)
    with budget.reserve(10**9, "query"):  # nothing else held: admitted (bounded by the pixel limits)
        assert budget.in_flight_bytes == 10**9
    with pytest.raises(RuntimeError), budget.reserve(5, "query"):
        raise RuntimeError("boom")
    assert budget.in_flight_bytes == 0 and budget.holders == 0
    with pytest.raises(ValueError):
        MemoryBudget(0)
