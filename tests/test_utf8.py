"""Invalid UTF-8 anywhere in a JSON input (detection file, nuScenes tables, splits.json, a tracking submission, a
JSON parameter file) is refused with a message naming the file and the byte offset, as the devkit's reader
refuses it; the offsets are checked against Python's own UTF-8 decoder."""

import json
import random
import re
import shutil

import pytest

from nebp_lightning import utf8
from nebp_lightning.bp.params import load_class_params
from nebp_lightning.data.detections import DetectionsFormatError, load_detections
from nebp_lightning.data.nuscenes import NuScenesFormatError, available_splits, load_tables
from nebp_lightning.errors import ConfigError
from nebp_lightning.eval.submission import SubmissionError, load_submission
from nebp_lightning.utf8 import first_invalid_utf8

SYNTHETIC = {"num_train_scenes": 2, "num_val_scenes": 1, "num_test_scenes": 1, "scene_seconds": 8,
             "objects_per_scene": 16}  # test_eval_cli's SMALL_DATA: the session's data cache holds it


def python_offset(data: bytes):
    try:
        data.decode("utf-8")
    except UnicodeDecodeError as error:
        return error.start, data.count(b"\n", 0, error.start) + 1
    return None


def split(data: bytes, cuts):
    bounds = [0, *sorted(cuts), len(data)]
    return [data[a:b] for a, b in zip(bounds, bounds[1:])]


def test_the_first_invalid_sequence_is_found_at_the_offset_python_reports_across_any_chunking():
    rng = random.Random(0)
    pieces = [b"a", b"\n", "é".encode(), "€".encode(), "𝄞".encode(), b"\xff", b"\xc3", b"\xe2\x82", b"\xed\xa0\x80",
              b"\xc0\xaf"]
    for _ in range(400):
        data = b"".join(rng.choice(pieces) for _ in range(rng.randint(0, 30)))
        cuts = [rng.randint(0, len(data)) for _ in range(rng.randint(0, 4))]
        assert first_invalid_utf8(split(data, cuts)) == python_offset(data), (data, cuts)
    # a character cut by a chunk boundary is valid; one cut off by the end of the data is not
    assert first_invalid_utf8([b'{"a": "\xe2', b'\x82\xac"}']) is None
    assert first_invalid_utf8([b'{"a": "x"}\n', b"\xe2\x82"]) == (11, 2)


def _box(token, **extra):
    return {"sample_token": token, "translation": [1.0, 2.0, 0.5], "size": [1.9, 4.5, 1.6],
            "rotation": [1.0, 0.0, 0.0, 0.0], "velocity": [0.0, 0.0], "detection_name": "car",
            "detection_score": 0.5, "attribute_name": "vehicle.moving", **extra}


def _detections(marker_at):
    """A detection file's bytes with one invalid byte (0xff) replacing the marker `@@` at one place."""
    content = {"meta": {"use_lidar": True, "note": "meta"}, "results": {
        "s1": [_box("s1"), _box("s1")], "s2": [_box("s2")]}}
    if marker_at == "meta":
        content["meta"]["note"] = "m@@ta"
    elif marker_at == "attribute_name":  # a field the reader ignores (msgspec skips it unchecked)
        content["results"]["s1"][1]["attribute_name"] = "vehicle.m@@ving"
    elif marker_at == "detection_name":
        content["results"]["s2"][0]["detection_name"] = "c@@r"
    elif marker_at == "sample token":
        content["results"]["s@@3"] = []
    return json.dumps(content, indent=1).encode().replace(b"@@", b"\xff", 1)


@pytest.mark.parametrize("marker_at", ["meta", "attribute_name", "detection_name", "sample token"])
def test_a_detection_file_with_invalid_utf8_anywhere_is_refused_naming_the_file_and_the_offset(marker_at, tmp_path,
                                                                                               monkeypatch):
    data = _detections(marker_at)
    path = tmp_path / "detections.json"
    path.write_bytes(data)
    offset = data.index(b"\xff")
    line = data.count(b"\n", 0, offset) + 1
    with pytest.raises(DetectionsFormatError) as error:
        load_detections(path)
    assert str(error.value).startswith(f"{path}: not valid UTF-8 at byte offset {offset} (line {line}, byte 0xff)")
    monkeypatch.setattr(utf8, "CHUNK_BYTES", 7)  # the offset does not depend on where the chunks fall
    with pytest.raises(DetectionsFormatError, match=f"at byte offset {offset} "):
        load_detections(path)


def test_a_detection_file_with_valid_non_ascii_text_is_read(tmp_path):
    path = tmp_path / "detections.json"
    path.write_bytes(json.dumps({"meta": {"note": "Fahrzeug fährt €"}, "results": {"s1": [_box("s1")]}},
                                ensure_ascii=False).encode())
    assert len(load_detections(path)["s1"]["car"]) == 1


@pytest.fixture()
def table_root(data_cache, tmp_path):
    """A copy of a tiny generated data root's tables (data root, version)."""
    from nebp_lightning.data.resolve import resolve_data

    paths = resolve_data({"kind": "synthetic", "synthetic": SYNTHETIC})
    root = tmp_path / "root"
    shutil.copytree(paths.dataroot / paths.version, root / paths.version)
    return root, paths.version


def _corrupt(path, old: bytes):
    data = path.read_bytes()
    assert old in data
    data = data.replace(old, old[:1] + b"\xfe" + old[2:], 1)
    path.write_bytes(data)
    offset = data.index(b"\xfe")
    return offset, data.count(b"\n", 0, offset) + 1


def test_a_table_with_invalid_utf8_is_refused_before_the_devkit_reads_it(table_root):
    root, version = table_root
    table = root / version / "category.json"
    offset, line = _corrupt(table, b'"description"')
    with pytest.raises(NuScenesFormatError, match=re.escape(f"{table}: not valid UTF-8 at byte offset {offset} "
                                                            f"(line {line}, byte 0xfe)")):
        load_tables(root, version)


def test_splits_json_with_invalid_utf8_is_refused(table_root):
    root, version = table_root
    splits = root / version / "splits.json"
    data = b'{"mine": ["scene-\xff1"]}'
    splits.write_bytes(data)
    offset = data.index(b"\xff")
    with pytest.raises(NuScenesFormatError, match=re.escape(f"{splits}: not valid UTF-8 at byte offset {offset} "
                                                            f"(line 1, byte 0xff)")):
        available_splits(root, version)


def test_a_submission_and_a_json_parameter_file_with_invalid_utf8_are_refused(tmp_path):
    submission = tmp_path / "tracking_results.json"
    data = b'{"meta": {"use_lidar": true, "note": "\x80"}, "results": {}}'
    submission.write_bytes(data)
    offset = data.index(b"\x80")
    with pytest.raises(SubmissionError, match=re.escape(f"{submission}: not valid UTF-8 at byte offset {offset} "
                                                        f"(line 1, byte 0x80)")):
        load_submission(submission)
    params = tmp_path / "params.json"
    data = b'{"car": {"survival_prob": 0.9}}\n{"\xc3"}'
    params.write_bytes(data)
    offset = data.index(b"\xc3")
    with pytest.raises(ConfigError, match=re.escape(f"{params}: not valid UTF-8 at byte offset {offset} "
                                                    f"(line 2, byte 0xc3)")):
        load_class_params(params)
