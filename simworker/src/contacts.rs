//! The narrow phase's query dispatcher: parry's, with the cuboid–cuboid contact manifold
//! computed without a heap allocation.
//!
//! The cube, the table and the finger pads are cuboids. On every full update of a cuboid–cuboid
//! manifold (whenever the two boxes moved relative to each other by more than 1 mm or 1°: a cube
//! shifting in the grip, landing after a reset, pushed over the table) parry's
//! `contact_manifold_cuboid_cuboid` clones the manifold's points into a new `Vec`, to carry each
//! surviving contact's warm-start impulses over to the new points. That clone was the largest
//! share of the physics step's heap allocations through episode resets (3 of every 4).
//! [`contact_manifold_cuboid_cuboid`] is parry 0.31's function with the old points copied into a
//! buffer that keeps its capacity (one per thread) instead — the same operations in the same
//! order, so the same manifold to the bit (tested against parry's below). Every other shape pair
//! and every other query goes on to parry's [`DefaultQueryDispatcher`] (a
//! [`QueryDispatcher::chain`]: `Unsupported` here means "ask the next one").
//!
//! Written here rather than patched into a vendored parry: the function is ~40 lines over parry's
//! public API, and parry's dispatcher is made to be extended this way.

use rapier3d::geometry::{ContactData, ContactManifoldData, NarrowPhase};
use rapier3d::parry::math::{Pose, Real, Vector};
use rapier3d::parry::query::details::{ContactManifoldsWorkspace, NormalConstraints};
use rapier3d::parry::query::{
    sat, ClosestPoints, Contact, ContactManifold, DefaultQueryDispatcher, NonlinearRigidMotion, PersistentQueryDispatcher, QueryDispatcher,
    ShapeCastHit, ShapeCastOptions, ShapeDistance, ShapeIntersection, TrackedContact, Unsupported,
};
use rapier3d::parry::shape::{Cuboid, PolygonalFeature, Shape};

/// A narrow phase that uses [`LiftDispatcher`] before parry's default.
pub fn narrow_phase() -> NarrowPhase {
    NarrowPhase::with_query_dispatcher(LiftDispatcher.chain(DefaultQueryDispatcher))
}

/// Handles the cuboid–cuboid contact manifolds; `Unsupported` for everything else.
#[derive(Clone, Copy, Debug, Default)]
pub struct LiftDispatcher;

/// parry 0.31's `contact_manifold_cuboid_cuboid` (3D), with the old points copied into `old`,
/// a buffer that keeps its capacity from call to call, instead of a fresh `Vec`.
pub fn contact_manifold_cuboid_cuboid<M, C: Default + Copy>(
    pos12: &Pose,
    cuboid1: &Cuboid,
    cuboid2: &Cuboid,
    prediction: Real,
    manifold: &mut ContactManifold<M, C>,
    old: &mut Vec<TrackedContact<C>>,
) {
    if manifold.try_update_contacts(pos12) {
        return;
    }
    let pos21 = &pos12.inverse();

    // Vertex–face, both ways, then edge–edge.
    let sep1 = sat::cuboid_cuboid_find_local_separating_normal_oneway(cuboid1, cuboid2, pos12);
    if sep1.0 > prediction {
        manifold.clear();
        return;
    }
    let sep2 = sat::cuboid_cuboid_find_local_separating_normal_oneway(cuboid2, cuboid1, pos21);
    if sep2.0 > prediction {
        manifold.clear();
        return;
    }
    let sep3 = sat::cuboid_cuboid_find_local_separating_edge_twoway(cuboid1, cuboid2, pos12);
    if sep3.0 > prediction {
        manifold.clear();
        return;
    }

    // The best combination of features, and the polygons to clip.
    let mut best_sep = sep1;
    if sep2.0 > sep1.0 && sep2.0 > sep3.0 {
        best_sep = (sep2.0, pos12.rotation * -sep2.1);
    } else if sep3.0 > sep1.0 {
        best_sep = sep3;
    }

    // The old points, for the impulse transfer (parry clones them into a new `Vec`).
    old.clear();
    old.extend_from_slice(&manifold.points);
    manifold.clear();

    let local_n2 = pos21.rotation * -best_sep.1;
    // Everything in the local space of `cuboid1` for the clipping.
    let feature1 = cuboid1.support_feature(best_sep.1);
    let feature2 = cuboid2.support_feature(local_n2);
    PolygonalFeature::contacts(pos12, pos21, best_sep.1, local_n2, &feature1, &feature2, manifold, false);
    manifold.local_n1 = best_sep.1;
    manifold.local_n2 = local_n2;

    // Transfer the impulses.
    manifold.match_contacts(old);
}

thread_local! {
    /// [`contact_manifold_cuboid_cuboid`]'s buffer of old points, one per thread (the narrow
    /// phase of an env runs on the thread that steps it).
    static OLD_POINTS: std::cell::RefCell<Vec<TrackedContact<ContactData>>> = const { std::cell::RefCell::new(Vec::new()) };
}

impl PersistentQueryDispatcher<ContactManifoldData, ContactData> for LiftDispatcher {
    fn contact_manifolds(
        &self,
        pos12: &Pose,
        g1: &dyn Shape,
        g2: &dyn Shape,
        prediction: Real,
        manifolds: &mut Vec<ContactManifold<ContactManifoldData, ContactData>>,
        _workspace: &mut Option<ContactManifoldsWorkspace>,
    ) -> Result<(), Unsupported> {
        // parry's path for two convex, non-composite shapes: one manifold, made on first use.
        if g1.as_cuboid().is_none() || g2.as_cuboid().is_none() {
            return Err(Unsupported);
        }
        if manifolds.is_empty() {
            manifolds.push(ContactManifold::new());
        }
        self.contact_manifold_convex_convex(pos12, g1, g2, None, None, prediction, &mut manifolds[0])
    }

    fn contact_manifold_convex_convex(
        &self,
        pos12: &Pose,
        g1: &dyn Shape,
        g2: &dyn Shape,
        _normal_constraints1: Option<&dyn NormalConstraints>,
        _normal_constraints2: Option<&dyn NormalConstraints>,
        prediction: Real,
        manifold: &mut ContactManifold<ContactManifoldData, ContactData>,
    ) -> Result<(), Unsupported> {
        let (Some(c1), Some(c2)) = (g1.as_cuboid(), g2.as_cuboid()) else {
            return Err(Unsupported);
        };
        OLD_POINTS.with_borrow_mut(|old| contact_manifold_cuboid_cuboid(pos12, c1, c2, prediction, manifold, old));
        Ok(())
    }
}

impl QueryDispatcher for LiftDispatcher {
    fn intersection_test(&self, _: &Pose, _: &dyn Shape, _: &dyn Shape) -> Result<ShapeIntersection, Unsupported> {
        Err(Unsupported)
    }
    fn distance(&self, _: &Pose, _: &dyn Shape, _: &dyn Shape) -> Result<ShapeDistance, Unsupported> {
        Err(Unsupported)
    }
    fn contact(&self, _: &Pose, _: &dyn Shape, _: &dyn Shape, _: Real) -> Result<Option<Contact>, Unsupported> {
        Err(Unsupported)
    }
    fn closest_points(&self, _: &Pose, _: &dyn Shape, _: &dyn Shape, _: Real) -> Result<ClosestPoints, Unsupported> {
        Err(Unsupported)
    }
    fn cast_shapes(
        &self,
        _: &Pose,
        _: Vector,
        _: &dyn Shape,
        _: &dyn Shape,
        _: ShapeCastOptions,
    ) -> Result<Option<ShapeCastHit>, Unsupported> {
        Err(Unsupported)
    }
    fn cast_shapes_nonlinear(
        &self,
        _: &NonlinearRigidMotion,
        _: &dyn Shape,
        _: &NonlinearRigidMotion,
        _: &dyn Shape,
        _: Real,
        _: Real,
        _: bool,
    ) -> Result<Option<ShapeCastHit>, Unsupported> {
        Err(Unsupported)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_pcg::Pcg64;
    use rapier3d::parry::query::details::contact_manifold_cuboid_cuboid as parrys;

    /// Ours gives parry's manifold to the bit — points, features, normals and the impulses
    /// carried over — along random walks of two boxes through touching, full updates (a
    /// shifted box), kept contacts and separation, with every point's impulses overwritten
    /// between steps as the solver does.
    #[test]
    fn cuboid_manifolds_are_parrys_bit_for_bit() {
        let mut rng = Pcg64::seed_from_u64(7);
        let (mut full_updates, mut carried) = (0usize, 0usize);
        for _ in 0..200 {
            let half = |rng: &mut Pcg64| Vector::new(rng.random_range(0.01..0.3), rng.random_range(0.01..0.3), rng.random_range(0.01..0.3));
            let (c1, c2) = (Cuboid::new(half(&mut rng)), Cuboid::new(half(&mut rng)));
            let reach = (c1.half_extents + c2.half_extents).length();
            let mut t = Vector::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)) * reach * 0.6;
            let mut r = Vector::new(rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0));
            let (mut theirs, mut ours) = (ContactManifold::<(), ContactData>::new(), ContactManifold::<(), ContactData>::new());
            let mut old = Vec::new();
            for step in 0..40 {
                // Mostly small moves (kept contacts), sometimes a jump (a full update).
                let scale = if rng.random_bool(0.2) { 0.2 } else { 2e-4 };
                t += Vector::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)) * reach * scale;
                r += Vector::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)) * scale;
                let pos12 = Pose::new(t, r);
                let had = theirs.points.len();
                parrys(&pos12, &c1, &c2, 0.01, &mut theirs);
                contact_manifold_cuboid_cuboid(&pos12, &c1, &c2, 0.01, &mut ours, &mut old);
                assert_eq!(format!("{theirs:?}"), format!("{ours:?}"), "step {step}");
                full_updates += (had > 0 && scale > 1e-3) as usize;
                carried += ours.points.iter().filter(|p| p.data.impulse != 0.0).count();
                // The solver's impulses for the next update to carry over.
                for (a, b) in theirs.points.iter_mut().zip(&mut ours.points) {
                    let v = rng.random_range(0.0..1.0);
                    (a.data.impulse, b.data.impulse) = (v, v);
                }
            }
        }
        assert!(full_updates > 100 && carried > 1000, "{full_updates} full updates, {carried} impulses carried over");
    }
}
