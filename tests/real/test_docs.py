"""The camera file shown in docs/real-data.md is a valid camera file."""

from pathlib import Path

from mamba_policy.real import CameraConfig

DOC = Path(__file__).resolve().parents[2] / "docs" / "real-data.md"


def test_the_documented_camera_file_loads(tmp_path):
    text = DOC.read_text()
    block = text.split("```yaml\n", 1)[1].split("```", 1)[0]
    (tmp_path / "camera.yaml").write_text(block)
    cam = CameraConfig.load(tmp_path / "camera.yaml")
    assert cam.intrinsics.width == 848 and cam.voxel == 0.005 and cam.num_points == 1024
    assert abs(cam.extrinsics[2, 3] - 0.68944) < 1e-9
