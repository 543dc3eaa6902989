"""Shared test configuration: where the real motion-capture archives are.

CI clones the repository next to a `shared/` folder, so the archives sit in
`<repository>/../shared/data`; `UDE_DATA=/some/folder` points elsewhere. Tests that need
them skip, naming the folder, when an archive is absent (a user's fresh clone).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DATA_ENV = "UDE_DATA"


def shared_data_dir() -> Path:
    """$UDE_DATA if set, else <repository>/../shared/data."""
    return Path(os.environ[DATA_ENV]) if os.environ.get(DATA_ENV) else REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data():
    """A function giving the path of each named archive, skipping the test if one is absent."""
    folder = shared_data_dir()

    def archives(*names: str) -> list[Path]:
        paths = [folder / n for n in names]
        missing = [p.name for p in paths if not p.is_file()]
        if missing:
            pytest.skip(f"{', '.join(missing)} not found in {folder} (integration test; set {DATA_ENV} "
                        "to the folder holding the motion archives)")
        return paths

    return archives


@pytest.fixture(scope="session")
def pulse_song(tmp_path_factory):
    """A function giving the path of a wav (written once per session) of a 440 Hz tone
    pulsing at 120 BPM, `seconds` long, mono or stereo: music enough for the engine's
    audio features and beat tracker."""
    made: dict[tuple[float, bool], Path] = {}

    def song(seconds: float, stereo: bool = False) -> Path:
        if (seconds, stereo) not in made:
            import numpy as np
            import soundfile as sf

            sr = 22050
            t = np.arange(int(sr * seconds)) / sr
            y = 0.3 * np.sin(2 * np.pi * 440 * t) * (np.sin(2 * np.pi * 2 * t) > 0.5)
            path = tmp_path_factory.mktemp("audio") / "song.wav"
            sf.write(path, np.stack([y, y], 1) if stereo else y, sr)
            made[seconds, stereo] = path
        return made[seconds, stereo]

    return song
