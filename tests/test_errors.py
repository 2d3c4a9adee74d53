"""pih.errors: the one-line error types survive the trip from a worker process (pickling)."""

from __future__ import annotations

import pickle

import pytest

from pih.errors import CheckpointError, DataFormatError, PiHError, SceneError
from pih.record import NothingToRecord


@pytest.mark.parametrize("cls", [DataFormatError, NothingToRecord])
def test_path_errors_round_trip_through_pickle(cls):
    e = pickle.loads(pickle.dumps(cls("/data/scene_1", "no future")))
    assert type(e) is cls and str(e) == "/data/scene_1: no future"
    assert e.path == "/data/scene_1" and e.reason == "no future"


@pytest.mark.parametrize("cls", [PiHError, SceneError, CheckpointError])
def test_message_errors_round_trip_through_pickle(cls):
    e = pickle.loads(pickle.dumps(cls("bad thing")))
    assert type(e) is cls and str(e) == "bad thing"
