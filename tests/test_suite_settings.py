"""The suite's own settings (tests/conftest.py): threads shared out among pytest-xdist workers, and the tests of a
module that share a module-scoped fixture kept on one worker."""

from __future__ import annotations

import pytest

from tests import conftest


@pytest.mark.parametrize("workers,cores,expected", [(None, 2, None), ("1", 2, None), ("2", 2, 1), ("2", 16, 8),
                                                    ("4", 2, 1), ("3", 8, 2)])  # fmt: skip
def test_each_worker_gets_its_share_of_the_usable_cores(monkeypatch, workers, cores, expected):
    from handpose.utils import hardware

    if workers is None:
        monkeypatch.delenv("PYTEST_XDIST_WORKER_COUNT", raising=False)
    else:
        monkeypatch.setenv("PYTEST_XDIST_WORKER_COUNT", workers)
    monkeypatch.setattr(hardware, "usable_cores", lambda: cores)
    assert conftest._worker_threads() == expected


@pytest.fixture(scope="module")
def shared() -> object:
    return object()


def test_a_test_with_a_module_fixture_is_grouped_by_its_module(shared, request):
    marker = request.node.get_closest_marker("xdist_group")
    assert marker is not None and marker.args == (request.node.module.__name__,)


def test_a_test_without_one_is_left_free(request):
    assert request.node.get_closest_marker("xdist_group") is None
