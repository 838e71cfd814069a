"""The published TaxiNet networks (Katz et al. 2022, sisl/VerifyGAN, MIT): where to get them, and their checksums.

`--camera gan` needs TinyTaxiNet (the estimator) and the GAN generator (the camera), two NNet files
that GUARDIAN does not ship. `guardian models` fetches them from the public repository at a pinned
commit (or copies a local copy) into the cache's `models/` folder, checking each file's SHA-256;
the runway scenario then finds them there without `--models-dir`.
"""

from __future__ import annotations

import hashlib
import shutil
import urllib.request
from pathlib import Path

from guardian.cache import cache_dir

SOURCE = "https://raw.githubusercontent.com/sisl/VerifyGAN/8999a1cd02780553190a93992a98986ab5399f45"
GENERATOR_FILE = "taxinet_gan_generator.nnet"
TINY_TAXINET_FILE = "TinyTaxiNet.nnet"
# local name: (path in the repository, SHA-256 of the file)
PUBLISHED = {
    TINY_TAXINET_FILE: ("models/TinyTaxiNet.nnet",
                        "2690f3a37ecf337a70b03f3190c8b0b3cb969be7bf5da486f6d754a902071e57"),
    GENERATOR_FILE: ("src/gan_training/generators/supervised_mlp.nnet",
                     "88708419b8379f2ae46316d6c9c9e334caf61a3b11a639a573651451ae121fd0"),
}


def models_folder(cache: str | Path | None = None) -> Path:
    """Returns the cache's folder of published models (`cache` overrides the cache directory)."""
    return cache_dir(cache) / "models"


def sha256(path: Path) -> str:
    """Returns the file's SHA-256 as hex."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def missing(folder: Path) -> list[str]:
    """Returns the published files absent from `folder` or whose checksum differs."""
    return [name for name, (_, digest) in PUBLISHED.items()
            if not (folder / name).is_file() or sha256(folder / name) != digest]


def fetch(destination: Path, source: str | Path = SOURCE) -> list[Path]:
    """Writes the published files into `destination` from `source` (a URL base of the repository at its
    commit, or a local folder holding them by their local names) and returns their paths; raises
    ValueError where a file's checksum differs (nothing is kept then)."""
    destination.mkdir(parents=True, exist_ok=True)
    local = not str(source).startswith(("https://", "http://", "file://"))
    written = []
    for name, (repository_path, digest) in PUBLISHED.items():
        target, partial = destination / name, destination / f"{name}.part"
        if local:
            shutil.copyfile(Path(source) / name, partial)
        else:
            with urllib.request.urlopen(f"{str(source).rstrip('/')}/{repository_path}", timeout=60) as response:
                partial.write_bytes(response.read())
        if sha256(partial) != digest:
            partial.unlink()
            raise ValueError(f"{name} from {source}: SHA-256 {digest} expected; the file differs and was not kept")
        partial.replace(target)
        written.append(target)
    return written
