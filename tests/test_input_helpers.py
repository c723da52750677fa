"""The shared readers and guards: strict JSON, HDF5 opening, array schemas, numpy's warnings in
words, the rollout estimate."""

import json

import h5py
import numpy as np
import pytest

from clothjax import atomic
from clothjax.errors import FileFormatError, InputError, MissingInput
from clothjax.estimate import check_fits, rollout_cost
from clothjax.h5_check import open_h5
from clothjax.npz_check import Spec, check_arrays, load_npz
from clothjax.numeric_notes import numeric_notes


def test_json_written_and_read_strictly(tmp_path):
    p = tmp_path / "fit.json"
    atomic.write_json(p, {"interval_95": [0.0, np.inf], "s": float("nan")})
    doc = atomic.read_json(p, required=("interval_95",))
    assert doc["interval_95"] == [0.0, None] and doc["interval_95_reason"] == "+infinity at [1]"
    assert doc["s"] is None and "NaN" in doc["s_reason"]
    p.write_text('{"a": NaN}')
    with pytest.raises(FileFormatError, match=r"fit.json: cannot read it as fit.json: NaN is not JSON"):
        atomic.read_json(p)
    p.write_text('{"a": [1, 2')
    with pytest.raises(FileFormatError, match=r"not valid JSON at line 1 column 12 \(Expecting .,. delimiter\); truncated"):
        atomic.read_json(p)
    p.write_text("[1]")
    with pytest.raises(FileFormatError, match=r"holds a JSON list, expected fit.json"):
        atomic.read_json(p)
    with pytest.raises(MissingInput, match="nope.json: nope.json not found"):
        atomic.read_json(tmp_path / "nope.json")


def test_h5_truncated_or_foreign_is_named(tmp_path):
    p = tmp_path / "posterior.h5"
    with h5py.File(p, "w") as h:
        h["chain"] = np.zeros((4, 3))
    with open_h5(p) as h:
        check_arrays(p, h, {"chain": Spec(("S", 3), "f")})
        with pytest.raises(FileFormatError, match=r"chain has shape \(4, 3\), expected \(S, 2\)"):
            check_arrays(p, h, {"chain": Spec(("S", 2), "f")})
    p.write_bytes(p.read_bytes()[:100])
    with pytest.raises(FileFormatError, match="posterior.h5: cannot open it as posterior.h5: truncated"):
        open_h5(p)
    p.write_text("not hdf5")
    with pytest.raises(FileFormatError, match="not an HDF5 file"):
        open_h5(p)


def test_schema_names_key_shape_and_size(tmp_path):
    p = tmp_path / "a.npz"
    np.savez(p, x=np.zeros((3, 2)), y=np.zeros(4, np.int64))
    data = load_npz(p)
    schema = {"x": Spec(("N", 2), "f"), "y": Spec(("N",), "iu"), "z": Spec((), "f", required=False)}
    with pytest.raises(FileFormatError, match=r"a.npz: y has shape \(4,\), expected \(N,\) with N = 3 \(from x\)"):
        check_arrays(p, data, schema)
    assert check_arrays(p, data, {"x": Spec(("N", ...), "f")}) == {"N": 3}


def test_numpy_warnings_become_notes():
    notes = []
    with numeric_notes("the 95 % interval of k_bend", notes):
        np.exp(np.array([1000.0, 2000.0]))
        np.exp(np.array([1000.0]))
    assert notes == ["the 95 % interval of k_bend: overflow (a value beyond the largest float, taken as "
                     "infinity) in exp"]


def test_rollout_estimate_refuses_what_cannot_fit():
    small = rollout_cost(25 * 25, 100, 10)
    big = rollout_cost(2001 * 2001, 100, 10, tangents=3)
    assert small.bytes < 2e9 and big.bytes > 1e11 and big.seconds > 100 * small.seconds
    check_fits(small, where="cloth.patches", available=8e9)
    with pytest.raises(InputError, match=r"cloth.patches: the rollout would need about \d+\.\d GB .* more than "
                                         r"the 8.0 GB free"):
        check_fits(big, where="cloth.patches", available=8e9)
    assert "4,004,001 vertices" in big.describe()
    json.dumps(atomic.strict_json({"gb": big.bytes / 1e9}), allow_nan=False)

