"""slam_service.io.sequence_source: unsafe member names refused, names normalised, limits validated."""

from __future__ import annotations

import pytest

from slam_service.io.sequence_source import ArchiveError, ArchiveLimits, safe_member_name


@pytest.mark.parametrize(
    ("raw", "what"),
    [
        ("../evil.txt", "traversal"),
        ("a/../../evil.txt", "traversal"),
        ("/etc/passwd", "absolute"),
        ("C:/windows/evil", "absolute"),
        ("a\\..\\evil", "backslash"),
        ("a\x00b", "NUL"),
        ("./", "empty"),
    ],
)
def test_unsafe_member_names_are_refused(raw: str, what: str) -> None:
    with pytest.raises(ArchiveError, match=what):
        safe_member_name(raw, "x.zip")


def test_member_names_are_normalised() -> None:
    assert safe_member_name("./a//b/./c.png", "x") == "a/b/c.png"


def test_limits_are_validated() -> None:
    with pytest.raises(ArchiveError, match="max_members"):
        ArchiveLimits(max_members=0)
    with pytest.raises(ArchiveError, match="max_compression_ratio"):
        ArchiveLimits(max_compression_ratio=0.5)
    d = ArchiveLimits()
    assert d.max_total_bytes >= 8 * (1 << 30) and d.max_members >= 10_000  # a few-GB sequence fits
