"""service.upload_staging: client file names reduced to safe names."""

from __future__ import annotations

from slam_service.service.upload_staging import safe_filename


def test_client_file_names_are_reduced_to_safe_names() -> None:
    assert safe_filename("../../etc/passwd") == "passwd"
    assert safe_filename("C:\\x\\my seq.zip") == "my_seq.zip"
    assert safe_filename(".hidden.tar") == "hidden.tar"
    assert safe_filename(None) == safe_filename("") == safe_filename("...") == "archive"
    assert len(safe_filename("a" * 500)) == 120
