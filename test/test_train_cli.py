"""vift_train refuses options that its mode or scheduler would ignore, before any data is read."""
from __future__ import annotations

import pytest

from vift_ros.train.cli import main


@pytest.mark.parametrize('extra, message', [
    (['--mode', 'inertial', '--encoder', 'vf_512_if_256_3e-05.model'],
     '--encoder applies to the image modes (latent, end2end, pairs); --mode inertial uses no images'),
    (['--mode', 'inertial', '--camera', 'image_0', '--img-h', '128', '--img-w', '256'],
     '--camera, --img-h, --img-w apply to the image modes'),
    (['--mode', 'pairs', '--encoder', 'random', '--loss', 'l1', '--head-init'],
     '--loss, --head-init: mode pairs trains the encoders through its own head and loss'),
    (['--mode', 'inertial', '--scheduler', 'cosine', '--restart-epochs', '10'],
     '--restart-epochs applies to --scheduler restarts only (got --scheduler cosine)'),
])
def test_ignored_options_are_refused(extra, message, tmp_path, capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(['--kitti-root', str(tmp_path / 'nowhere'), '--out', str(tmp_path / 'run'), *extra])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / 'run').exists()
