import msgpack
import numpy as np
import pytest

from handvla.inference.wire import (
    MAX_ARRAY_LEN,
    MAX_CONTAINERS,
    MAX_DEPTH,
    MAX_MAP_LEN,
    MAX_STR_BYTES,
    WireError,
    packb,
    unpackb,
)


def test_roundtrip():
    obj = {
        "image": np.arange(24, dtype=np.uint8).reshape(2, 4, 3),
        "state": np.linspace(0, 1, 5, dtype=np.float32),
        "mask": np.array([True, False]),
        "n": np.int64(3),
        "text": "hi",
        "nested": {"x": [1, 2.5]},
    }
    out = unpackb(packb(obj))
    for key in ("image", "state", "mask"):
        assert out[key].dtype == obj[key].dtype
        np.testing.assert_array_equal(out[key], obj[key])
    assert out["n"] == 3 and isinstance(out["n"], np.int64)
    assert out["text"] == "hi" and out["nested"] == {"x": [1, 2.5]}


def test_layout_is_openpis():
    raw = msgpack.unpackb(packb({"a": np.zeros((2, 3), np.float32)}))
    entry = raw["a"]
    assert entry[b"__ndarray__"] is True and entry[b"dtype"] == "<f4" and entry[b"shape"] == [2, 3]
    assert len(entry[b"data"]) == 24


@pytest.mark.parametrize(
    "payload",
    [
        b"\xc1garbage",
        msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 3, b"dtype": "<f4", b"shape": [1]}),
        msgpack.packb({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}),
        msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "nonsense", b"shape": [0]}),
        msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [-1]}),
        msgpack.packb({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [1 << 20, 1 << 20]}),
    ],
)
def test_malformed(payload):
    with pytest.raises(WireError):
        unpackb(payload)


def test_refuses_object_arrays():
    with pytest.raises(WireError):
        packb({"a": np.array([object()])})


def _nested(depth):
    obj = 0
    for _ in range(depth):
        obj = [obj]
    return obj


@pytest.mark.parametrize(
    ("payload", "match"),
    [
        (
            msgpack.packb({str(k): [{}] * 100 for k in range(MAX_CONTAINERS // 100 + 1)}),
            "more than",
        ),  # empty maps
        (msgpack.packb({"a": [[] for _ in range(MAX_ARRAY_LEN)]}), "more than"),
        (msgpack.packb(list(range(MAX_ARRAY_LEN + 1))), "max_array_len"),
        (msgpack.packb({str(k): 0 for k in range(MAX_MAP_LEN + 1)}), "max_map_len"),
        (msgpack.packb("x" * (MAX_STR_BYTES + 1)), "max_str_len"),
        (b"\xdd\xff\xff\xff\xff", "max_array_len"),  # a header claiming 4 G elements, nothing behind it
        (msgpack.packb(_nested(MAX_DEPTH + 1)), "deeper"),
        (msgpack.packb(msgpack.ExtType(1, b"x")), "max_ext_len"),
    ],
)
def test_decoding_is_bounded(payload, match):
    with pytest.raises(WireError, match=match):
        unpackb(payload)


def test_bounds_leave_real_messages_alone():
    assert unpackb(msgpack.packb(_nested(MAX_DEPTH - 1))) == _nested(MAX_DEPTH - 1)
    obs = {
        "image": np.zeros((480, 640, 3), np.uint8),
        "state": list(np.zeros(122).tolist()),
        "text": "a" * 1000,
    }
    out = unpackb(packb(obs))
    assert out["image"].shape == (480, 640, 3) and len(out["state"]) == 122
