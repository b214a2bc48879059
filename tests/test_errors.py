"""FormatError survives the trip out of a worker process (pickle)."""
import pickle
from concurrent.futures import ProcessPoolExecutor

import pytest

from torchgesture.errors import FormatError


def _raise(path):
    raise FormatError(path, "expected 6 channels, got 3", line=12)


def test_format_error_pickles_with_its_fields():
    err = pickle.loads(pickle.dumps(FormatError("take.bvh", "no MOTION section", line=4)))
    assert type(err) is FormatError
    assert (err.path, err.message, err.line, str(err)) == ("take.bvh", "no MOTION section", 4,
                                                           "take.bvh:4: no MOTION section")
    assert str(pickle.loads(pickle.dumps(FormatError("corpus", "no session")))) == "corpus: no session"


def test_format_error_reaches_the_caller_of_a_process_pool():
    with ProcessPoolExecutor(1) as pool, pytest.raises(FormatError, match=r"take\.bvh:12: expected 6 channels"):
        pool.submit(_raise, "take.bvh").result()
