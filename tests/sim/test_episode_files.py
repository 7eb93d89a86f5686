"""Episode files named by peers: only regular files under the configured folders, bounded in size,
decompression and cache (docs/security.md)."""

from __future__ import annotations

import gzip
import os
from pathlib import Path

import pytest

from agentvln.services.sim.episodes import EpisodeFiles, generate_split, save_episodes
from agentvln.shared.files import AllowedFiles, FileRefused, FileTooLarge


@pytest.fixture(scope="module")
def episodes_bytes(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    path = tmp_path_factory.mktemp("gen") / "eps.json"
    save_episodes(path, [e for _, eps in generate_split("val_unseen", 1, 2) for e in eps])
    return path.read_bytes()


@pytest.fixture
def layout(tmp_path: Path, episodes_bytes: bytes) -> tuple[Path, Path]:
    """``allowed/`` with an episode file, ``outside/`` with another and a secret beside it."""
    allowed, outside = tmp_path / "allowed", tmp_path / "outside"
    (allowed / "sub").mkdir(parents=True)
    outside.mkdir()
    (allowed / "sub" / "eps.json").write_bytes(episodes_bytes)
    (outside / "eps.json").write_bytes(episodes_bytes)
    (outside / "secret").write_text("not json")
    return allowed, outside


def _files(allowed: Path, max_bytes: int = 1 << 24, cache_files: int = 4) -> EpisodeFiles:
    return EpisodeFiles(AllowedFiles.of([allowed], [], max_bytes=max_bytes, what="episodes_file"), cache_files)


def test_a_file_under_a_folder_is_read_by_absolute_or_relative_path(layout: tuple[Path, Path]) -> None:
    allowed, _ = layout
    files = _files(allowed)
    assert files.episode(str(allowed / "sub" / "eps.json"), "0").episode_id == 0
    assert files.episode("sub/eps.json", "1").episode_id == 1
    assert files.cached == 1  # both spellings are one file


@pytest.mark.parametrize("name", ["outside/eps.json", "outside/secret", "outside/missing", "allowed/../outside/secret",
                                  "allowed/sub/../../outside/eps.json", "/dev/zero", "/etc/passwd", "/proc/self/environ",
                                  "allowed/sub", "allowed/link-out", "allowed/fifo", "allowed/missing.json"])
def test_anything_else_is_refused_alike_and_the_error_names_no_path(layout: tuple[Path, Path], name: str) -> None:
    allowed, outside = layout
    os.symlink(outside / "secret", allowed / "link-out")
    os.mkfifo(allowed / "fifo")
    requested = name if name.startswith("/") else str(allowed.parent / name)
    with pytest.raises(FileRefused) as exc:
        _files(allowed).episode(requested, "0")
    assert str(exc.value) == "episodes_file names no regular file under the configured folders"


def test_relative_paths_cannot_climb_out(layout: tuple[Path, Path]) -> None:
    allowed, _ = layout
    with pytest.raises(FileRefused):
        _files(allowed).episode("../outside/eps.json", "0")


def test_a_symlink_within_the_folders_is_followed(layout: tuple[Path, Path]) -> None:
    allowed, _ = layout
    os.symlink(allowed / "sub" / "eps.json", allowed / "alias.json")
    files = _files(allowed)
    assert files.episode("alias.json", "0").episode_id == 0 and files.episode("sub/eps.json", "0")
    assert files.cached == 1


def test_the_configured_file_is_allowed_wherever_it_is(layout: tuple[Path, Path]) -> None:
    _, outside = layout
    files = EpisodeFiles(AllowedFiles.of([], [outside / "eps.json"], max_bytes=1 << 24))
    assert files.episode(str(outside / "eps.json"), "0").episode_id == 0
    with pytest.raises(FileRefused):
        files.episode(str(outside / "secret"), "0")


def test_too_large_files_and_gzip_bombs_are_refused(layout: tuple[Path, Path], episodes_bytes: bytes) -> None:
    allowed, _ = layout
    (allowed / "big.json").write_bytes(b" " * 5000)
    (allowed / "bomb.json.gz").write_bytes(gzip.compress(b" " * (64 << 20)))  # 64 MiB from 65 KB
    files = _files(allowed, max_bytes=4096)
    with pytest.raises(FileTooLarge, match="big.json is 5000 bytes"):
        files.episode("big.json", "0")
    with pytest.raises(FileTooLarge, match=r"bomb.json.gz decompresses to more than 1048576 bytes") as exc:
        _files(allowed, max_bytes=1 << 20).episode("bomb.json.gz", "0")
    assert str(allowed) not in str(exc.value)


def test_errors_about_allowed_files_name_them_relative_to_their_folder(layout: tuple[Path, Path]) -> None:
    allowed, _ = layout
    (allowed / "sub" / "bad.json").write_text('{"episodes": [{"episode_id": 0}]}')
    with pytest.raises(ValueError, match=r"^episode file sub/bad.json is malformed") as exc:
        _files(allowed).episode("sub/bad.json", "0")
    with pytest.raises(KeyError, match="no episode '99' in sub/eps.json"):
        _files(allowed).episode("sub/eps.json", "99")
    assert str(allowed) not in str(exc.value)


def test_the_cache_keeps_only_the_newest_files(layout: tuple[Path, Path], episodes_bytes: bytes) -> None:
    allowed, _ = layout
    for k in range(6):
        (allowed / f"e{k}.json").write_bytes(episodes_bytes)
    files = _files(allowed, cache_files=2)
    for k in range(6):
        files.episode(f"e{k}.json", "0")
        for spelling in (f"sub/../e{k}.json", f"./e{k}.json", str(allowed / f"e{k}.json")):
            files.episode(spelling, "0")
        assert files.cached <= 2


def test_an_edited_file_is_read_again(layout: tuple[Path, Path], episodes_bytes: bytes) -> None:
    allowed, _ = layout
    path = allowed / "sub" / "eps.json"
    files = _files(allowed)
    assert files.episode("sub/eps.json", "0")
    path.write_bytes(episodes_bytes.replace(b'"episode_id": 0', b'"episode_id": 70', 1))
    os.utime(path, ns=(1, 1))
    assert files.episode("sub/eps.json", "70").episode_id == 70
