"""pipelines.artifacts.manifest: validation of manifest.json."""

from __future__ import annotations

import pytest

from pipelines.artifacts import ArtifactError, Manifest


def test_manifest_validation():
    m = Manifest(stage="curate", fingerprint="0123456789abcdef", schema_version=1,
                 config={}, inputs={}, counts={}, wall_time_s=1, package_versions={},
                 created="2026-01-01T00:00:00+00:00", files={})
    d = m.to_dict()
    assert Manifest.from_dict(d).wall_time_s == 1.0
    bad_cases = [
        ({**d, "files": {"../x": {"size": 1, "sha256": "0" * 64}}}, "unsafe file path"),
        ({**d, "files": {"x": {"size": 1, "sha256": "zz"}}}, "file 'x' is malformed"),
        ({**d, "created": "2026-01-01T00:00:00"}, "UTC offset"),
        ({**d, "schema_version": "1"}, "schema_version has type str"),
        ({k: v for k, v in d.items() if k != "counts"}, "manifest lacks counts"),
        ({**d, "pickle": 1}, "unknown keys pickle"),
        ({**d, "manifest_version": 99}, "newer than this code supports"),
    ]
    for bad, msg in bad_cases:
        with pytest.raises(ArtifactError, match=msg):
            Manifest.from_dict(bad)
