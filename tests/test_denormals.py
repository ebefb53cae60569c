"""flush_denormals: denormal floats are zero inside the block (nested blocks too) and not after."""
import torch

from dig_models.denormals import flush_denormals


def _denormal_survives() -> bool:
    return float(torch.tensor([1e-40], dtype=torch.float32)[0] * 1.0) != 0.0


def test_flush_denormals_nests_and_restores(anny_body):
    from dig_models.skinning import GarmentSkinning, SkinningConfig

    assert _denormal_survives()  # torch's default
    with flush_denormals():
        assert not _denormal_survives()
        with flush_denormals():
            assert not _denormal_survives()
        assert not _denormal_survives()  # the inner block does not switch it off
        sk = GarmentSkinning(SkinningConfig(num_body_vertices=anny_body.num_vertices,
                                            num_pose_joints=anny_body.num_joints - 1, weight_width=16,
                                            weight_depth=1, pose_width=16, pose_depth=1))
        sk.prepare(anny_body, torch.zeros(4, 3))  # flushes inside, too
        assert not _denormal_survives()
    assert _denormal_survives()
    with flush_denormals(enabled=False):
        assert _denormal_survives()
