"""Depth-flip hypotheses: the mirrored bone keeps its image position and turns its subtree rigidly."""
import roma
import torch

from fitting.limbs import flip_rotation, minimal_rotation, rotate_subtree


def _posed(body, pose):
    betas, transl = torch.zeros(1, body.num_betas), torch.tensor([[0.05, -0.1, 3.0]])
    return betas, transl, body(betas, pose, transl)


def test_rotate_subtree_turns_the_subtree_about_the_joint(anny_body):
    b = anny_body
    g = torch.Generator().manual_seed(1)
    pose = 0.3 * torch.randn(1, b.num_joints, 3, generator=g)
    pose[0, 0] = torch.tensor([3.0, 0.2, 0.1])
    betas, transl, out = _posed(b, pose)
    q = roma.rotvec_to_rotmat(torch.tensor([0.4, -0.6, 0.5]))
    for joint, child in (("LeftUpLeg", "LeftLeg"), ("RightArm", "RightForeArm"), ("LeftLeg", "LeftFoot")):
        j, c = b.joint_index(joint), b.joint_index(child)
        new = b(betas, rotate_subtree(b, betas, pose, transl, j, q), transl).joints[0]
        want = out.joints[0, j] + q @ (out.joints[0, c] - out.joints[0, j])
        assert (new[c] - want).norm() < 1e-4 and (new[j] - out.joints[0, j]).norm() < 1e-6
        assert (new[b.parents[j]] - out.joints[0, b.parents[j]]).norm() < 1e-6  # the parents stay


def test_flip_mirrors_depth_and_keeps_the_image_position(anny_body):
    b = anny_body
    pose = torch.zeros(1, b.num_joints, 3)
    pose[0, 0] = torch.tensor([torch.pi, 0.0, 0.0])  # upright in the camera frame, facing it
    j, c = b.joint_index("LeftUpLeg"), b.joint_index("LeftLeg")
    _, _, straight = _posed(b, pose)
    assert flip_rotation(straight.joints[0, j], straight.joints[0, c]) is None  # in the image plane: no mirror
    pose[0, j] = torch.tensor([-1.0, 0.0, 0.0])  # the thigh raised ~57° about x
    betas, transl, out = _posed(b, pose)
    a, k = out.joints[0, j], out.joints[0, c]
    q = flip_rotation(a, k)
    assert q is not None
    new = b(betas, rotate_subtree(b, betas, pose, transl, j, q), transl).joints[0, c]
    v = a / a.norm()
    assert torch.dot(new - a, v) * torch.dot(k - a, v) < 0  # the knee's depth relative to the hip changed sign
    assert torch.isclose((new - a).norm(), (k - a).norm(), atol=1e-4)  # the bone keeps its length
    assert torch.allclose(new[:2] / new[2], k[:2] / k[2], atol=1e-4)  # and the knee its image position
    r = minimal_rotation(torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0]))
    assert torch.allclose(r @ torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0]), atol=1e-6)


def test_lift_bone_puts_the_child_on_its_keypoint_ray():
    from fitting.limbs import lift_bone

    joint, child = torch.tensor([0.1, 0.0, 3.0]), torch.tensor([0.1, 0.45, 3.0])  # a 45 cm bone hanging down
    ray = torch.tensor([0.25, 0.2, 3.0])  # the child's keypoint, up to scale
    new = joint + lift_bone(joint, child, ray) @ (child - joint)
    u = ray / ray.norm()
    assert torch.isclose((new - joint).norm(), torch.tensor(0.45), atol=1e-5)
    assert torch.allclose(new / new.norm(), u, atol=1e-5)  # on the ray ...
    assert new[2] < 3.0  # ... at the point nearer the camera
    far = torch.tensor([2.0, 0.0, 3.0])  # farther than the bone reaches: points at the ray's closest point
    d = lift_bone(joint, child, far) @ (child - joint)
    c = torch.dot(far / far.norm(), joint) * far / far.norm()
    assert torch.allclose(d / d.norm(), (c - joint) / (c - joint).norm(), atol=1e-5)
