//! The little 3-D math the viewers need on snapshot poses: rotate a vector, place a point of a
//! shape in the world. Quaternions are `[w, x, y, z]`, as in [`PoseSnapshot`].

use simworker::snapshot::PoseSnapshot;

/// `q · v · q⁻¹` for a unit quaternion `q = [w, x, y, z]`.
pub fn rotate(q: [f32; 4], v: [f32; 3]) -> [f32; 3] {
    let [w, x, y, z] = q;
    // t = 2 (q_xyz × v); v' = v + w t + q_xyz × t
    let t = [2.0 * (y * v[2] - z * v[1]), 2.0 * (z * v[0] - x * v[2]), 2.0 * (x * v[1] - y * v[0])];
    [v[0] + w * t[0] + (y * t[2] - z * t[1]), v[1] + w * t[1] + (z * t[0] - x * t[2]), v[2] + w * t[2] + (x * t[1] - y * t[0])]
}

/// The point `p` of a frame with pose `pose`, in the pose's parent frame.
pub fn transform(pose: &PoseSnapshot, p: [f32; 3]) -> [f32; 3] {
    let r = rotate(pose.quat, p);
    [pose.pos[0] + r[0], pose.pos[1] + r[1], pose.pos[2] + r[2]]
}

/// Hamilton product `a · b`.
pub fn quat_mul(a: [f32; 4], b: [f32; 4]) -> [f32; 4] {
    let [aw, ax, ay, az] = a;
    let [bw, bx, by, bz] = b;
    [
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ]
}

/// `outer ∘ inner`: a pose given in a frame whose own pose is `outer`, in `outer`'s parent.
pub fn compose(outer: &PoseSnapshot, inner: &PoseSnapshot) -> PoseSnapshot {
    PoseSnapshot { pos: transform(outer, inner.pos), quat: quat_mul(outer.quat, inner.quat) }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: [f32; 3], b: [f32; 3]) -> bool {
        a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-6)
    }

    #[test]
    fn quarter_turn_about_z_maps_x_to_y() {
        let h = std::f32::consts::FRAC_1_SQRT_2;
        let q = [h, 0.0, 0.0, h];
        assert!(close(rotate(q, [1.0, 0.0, 0.0]), [0.0, 1.0, 0.0]));
        assert!(close(rotate(q, [0.0, 0.0, 1.0]), [0.0, 0.0, 1.0]));
    }

    #[test]
    fn compose_applies_the_inner_pose_first() {
        let h = std::f32::consts::FRAC_1_SQRT_2;
        let outer = PoseSnapshot { pos: [1.0, 0.0, 0.0], quat: [h, 0.0, 0.0, h] };
        let inner = PoseSnapshot { pos: [0.0, 0.0, 0.5], quat: [h, h, 0.0, 0.0] };
        let c = compose(&outer, &inner);
        assert!(close(c.pos, [1.0, 0.0, 0.5]));
        // The composed frame's z axis: inner turns z to −y, outer turns −y to +x.
        assert!(close(rotate(c.quat, [0.0, 0.0, 1.0]), [1.0, 0.0, 0.0]));
    }
}
