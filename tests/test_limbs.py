"""Depth-flip hypotheses: the mirrored bone keeps its image position and turns its subtree rigidly."""
import numpy as np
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


def test_hinge_rotation_turns_about_the_hinge():
    from fitting.limbs import hinge_rotation

    axis = torch.tensor([1.0, 0.0, 0.0])
    a = torch.tensor([0.0, 1.0, 0.0])
    b = torch.tensor([0.0, -0.8, -0.6])  # in the hinge plane, ~143° away: the smallest rotation's axis is not x
    q = hinge_rotation(a, b, axis)
    assert torch.allclose(q @ a, b, atol=1e-6) and torch.allclose(q @ axis, axis, atol=1e-6)
    off = torch.tensor([0.2, -0.8, -0.6])  # out of the plane: the rest by the smallest rotation
    q = hinge_rotation(a, off, axis)
    assert torch.allclose(q @ a, off / off.norm(), atol=1e-6)
    assert torch.dot(q @ axis, axis) > 0.97  # the axis itself barely turns


def test_lift_bone_bends_a_hinge_the_anatomical_way():
    """A knee (flexing backwards) takes the far point of its ray when only that one is reached by
    flexing; an elbow-like hinge (flexing forwards) keeps the near one."""
    from fitting.limbs import lift_bone

    knee, ankle = torch.tensor([0.1, 0.0, 3.0]), torch.tensor([0.1, 0.45, 3.0])  # camera frame, y down
    behind = knee + 0.45 * torch.tensor([0.0, 0.5, 0.75 ** 0.5])  # the shin bent 60° backwards (+z: away)
    axis = torch.tensor([-1.0, 0.0, 0.0])  # axis × bone points to the front (−z, towards the camera)
    new = knee + lift_bone(knee, ankle, behind, axis, bend=-1) @ (ankle - knee)
    assert torch.allclose(new, behind, atol=1e-5)
    near = knee + lift_bone(knee, ankle, behind, axis, bend=1) @ (ankle - knee)
    assert near[2] < 3.0 and torch.allclose(near / near.norm(), behind / behind.norm(), atol=1e-5)


def test_lifted_squat_keeps_the_shin_untwisted(anny_body):
    """A deep knee bend lifted from the rest pose: the shin's global orientation ends near the
    truth's (the smallest rotation to the near point left it 142° off, the foot backwards)."""
    from fitting.fit import FitConfig, Fitter
    from fitting.camera import Camera
    from fitting.inputs import BODY25_POINTS, Keypoints
    from fitting.synthetic import openpose_json

    b = anny_body
    cam = Camera(300.0, 300.0, 64.0, 64.0, 128, 128)
    pose = torch.zeros(1, b.num_joints, 3)
    pose[0, 0] = torch.tensor([torch.pi, 0.0, 0.0])
    transl = torch.tensor([[0.0, 0.1, 4.0]])
    pose[0, b.joint_index("RightUpLeg")] = torch.tensor([-1.3, 0.0, 0.0])  # thigh forwards
    pose[0, b.joint_index("RightLeg")] = torch.tensor([2.3, 0.0, 0.0])  # knee bent 132°: ankle behind it
    with torch.no_grad():
        out = b(None, pose, transl)
    kp = np.asarray(openpose_json(out, b, cam)["people"][0]["pose_keypoints_2d"]).reshape(25, 3)
    idx = sorted(BODY25_POINTS)
    keypoints = Keypoints(kp[idx, :2], kp[idx, 2], tuple(BODY25_POINTS[i] for i in idx))
    target = torch.zeros(128, 128, 3)
    target[20:110, 40:90, 0] = 1.0
    f = Fitter(b, {}, target, cam, FitConfig(), keypoints=keypoints, init={"transl": transl[0].numpy()})
    f.params.pose.data[0, 0] = pose[0, 0]
    shin = b.joint_index("RightLeg")

    def shin_error():
        with torch.no_grad():
            g = b(f.params.betas, f.params.pose, f.params.transl).transforms[0, shin, :3, :3]
        return float(torch.rad2deg(roma.rotmat_geodesic_distance(g, out.transforms[0, shin, :3, :3])))

    before = shin_error()
    f.lift_limbs()
    assert before > 45.0 and shin_error() < 25.0, (before, shin_error())  # without the hinge: 142°
