# Example BVH joint mapping (teamhoi/motion/formats/bvh.py; docs/motions.md) for a skeleton
# with a common naming (Hips, Spine, RightArm, ...), y up, facing +z, a T-pose rest pose and
# centimetres. Adapt the names to your file: `teamhoi motions import in.bvh out.npz --bvh-map this.yaml`.
# Checked for syntax by tests/unit/test_motion_formats.py; not validated on a third-party file.
up_axis: y
forward_axis: z
scale: 0.01
root: Hips
joints:
  abdomen: [Spine, Spine1]
  neck: [Neck, Head]
  right_shoulder: [RightShoulder, RightArm]
  right_elbow: [RightForeArm]
  left_shoulder: [LeftShoulder, LeftArm]
  left_elbow: [LeftForeArm]
  right_hip: [RightUpLeg]
  right_knee: [RightLeg]
  right_ankle: [RightFoot]
  left_hip: [LeftUpLeg]
  left_knee: [LeftLeg]
  left_ankle: [LeftFoot]
rest_alignment:
  right_upper_arm: [x, -90]
  right_lower_arm: [x, -90]
  right_hand: [x, -90]
  left_upper_arm: [x, 90]
  left_lower_arm: [x, 90]
  left_hand: [x, 90]
