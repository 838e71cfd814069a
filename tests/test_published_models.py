"""`guardian models`: the published NNet files fetched (from a folder or a URL) with their checksums checked."""

import pytest

from guardian.cli import main
from guardian.nn import published


def test_fetch_from_a_local_copy_and_from_a_url_checks_every_checksum(tmp_path, shared_dir):
    models = shared_dir / "models"
    assert main(["--quiet", "models", "--source", str(models), "--cache-dir", str(tmp_path / "cache")]) == 0
    folder = published.models_folder(tmp_path / "cache")
    assert published.missing(folder) == []
    assert main(["--quiet", "models", "--check", "--cache-dir", str(tmp_path / "cache")]) == 0
    # a URL base laid out as the repository is, read through urllib
    repository = tmp_path / "repository"
    for name, (path, _) in published.PUBLISHED.items():
        (repository / path).parent.mkdir(parents=True, exist_ok=True)
        (repository / path).write_bytes((models / name).read_bytes())
    written = published.fetch(tmp_path / "from-url", repository.as_uri())
    assert sorted(p.name for p in written) == sorted(published.PUBLISHED)


def test_an_altered_file_is_refused_and_not_kept(tmp_path, shared_dir):
    source = tmp_path / "source"
    source.mkdir()
    for name in published.PUBLISHED:
        (source / name).write_bytes((shared_dir / "models" / name).read_bytes())
    with open(source / published.GENERATOR_FILE, "ab") as handle:
        handle.write(b"\n")
    with pytest.raises(ValueError, match="SHA-256"):
        published.fetch(tmp_path / "out", source)
    assert not (tmp_path / "out" / published.GENERATOR_FILE).exists()
    assert main(["--quiet", "models", "--check", "--models-dir", str(tmp_path / "out")]) == 1


def test_run_help_lists_every_scenario(capsys):
    assert main(["run", "--help"]) == 0
    text = capsys.readouterr().out
    for name in ("scalar", "scalar-cbf", "landmarks", "taxinet"):
        assert f"  {name} " in text
    assert main(["run"]) == 2
