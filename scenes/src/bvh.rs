//! A bounding-volume hierarchy over a frame's primitives: binned surface-area-heuristic splits
//! (a street mixes 400 m sidewalks with 7 cm posts, where median splits do badly), nearest-hit
//! and any-hit traversal with an explicit stack.

use crate::math::{Ray, Vec3};
use crate::shapes::{slab, Shape, ShapeHit};

const LEAF_SIZE: usize = 4;
const BINS: usize = 12;
const MAX_DEPTH: usize = 48;
/// Cost of visiting a node relative to one primitive test.
const TRAVERSAL_COST: f32 = 1.0;

type Item = (u32, Vec3, Vec3, Vec3);

fn area(lo: Vec3, hi: Vec3) -> f32 {
    let e = (hi - lo).max(Vec3::ZERO);
    e.x * e.y + e.y * e.z + e.z * e.x
}

/// The best SAH split of `items`: `(axis, bin boundary, cost)`, binned on centroids.
fn best_split(items: &[Item], clo: Vec3, chi: Vec3) -> Option<(usize, f32, f32)> {
    let mut best: Option<(usize, f32, f32)> = None;
    for axis in 0..3 {
        let (lo, hi) = (clo[axis], chi[axis]);
        if hi - lo < 1e-6 {
            continue;
        }
        let scale = BINS as f32 / (hi - lo);
        let bin_of = |c: f32| (((c - lo) * scale) as usize).min(BINS - 1);
        let mut bounds =
            [(Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY), 0usize); BINS];
        for it in items {
            let b = &mut bounds[bin_of(it.3[axis])];
            b.0 = b.0.min(it.1);
            b.1 = b.1.max(it.2);
            b.2 += 1;
        }
        // Sweep from the right to get the right-hand side of every boundary, then from the left.
        let mut right = [(0.0f32, 0usize); BINS];
        let (mut rlo, mut rhi, mut rn) =
            (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY), 0);
        for k in (1..BINS).rev() {
            rlo = rlo.min(bounds[k].0);
            rhi = rhi.max(bounds[k].1);
            rn += bounds[k].2;
            right[k] = (if rn > 0 { area(rlo, rhi) } else { 0.0 }, rn);
        }
        let (mut llo, mut lhi, mut ln) =
            (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY), 0);
        for k in 1..BINS {
            llo = llo.min(bounds[k - 1].0);
            lhi = lhi.max(bounds[k - 1].1);
            ln += bounds[k - 1].2;
            let (ra, rn) = right[k];
            if ln == 0 || rn == 0 {
                continue;
            }
            let cost = area(llo, lhi) * ln as f32 + ra * rn as f32;
            if best.is_none_or(|b| cost < b.2) {
                best = Some((axis, lo + k as f32 / scale, cost));
            }
        }
    }
    best
}

#[derive(Debug, Clone)]
struct Node {
    min: Vec3,
    max: Vec3,
    /// Leaf: first primitive; inner: index of the left child (the right one follows its subtree).
    first: u32,
    /// Primitives in a leaf; 0 for inner nodes.
    count: u32,
    /// Inner nodes: index of the right child.
    right: u32,
}

/// The hierarchy; primitive indices refer to the order of `order`.
#[derive(Debug, Clone, Default)]
pub struct Bvh {
    nodes: Vec<Node>,
    /// Shape indices in leaf order.
    order: Vec<u32>,
}

impl Bvh {
    pub fn build(shapes: &[Shape]) -> Bvh {
        let mut items: Vec<Item> = shapes
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let (lo, hi) = s.bounds();
                (i as u32, lo, hi, (lo + hi) * 0.5)
            })
            .collect();
        let mut bvh =
            Bvh { nodes: Vec::with_capacity(2 * shapes.len() / LEAF_SIZE + 1), order: Vec::new() };
        if !items.is_empty() {
            bvh.build_node(&mut items, 0);
        }
        bvh.order = items.iter().map(|it| it.0).collect();
        bvh
    }

    /// Turns node `index` into a leaf over the next `n` slots of `order`.
    fn leaf(&mut self, index: u32, n: usize) -> u32 {
        self.nodes[index as usize].count = n as u32;
        // Leaves reserve their slots in `order`; the final order is written after the build.
        self.order.extend(std::iter::repeat_n(0, n));
        index
    }

    fn build_node(&mut self, items: &mut [Item], depth: usize) -> u32 {
        let offset = self.order.len();
        let (mut lo, mut hi) = (items[0].1, items[0].2);
        let (mut clo, mut chi) = (items[0].3, items[0].3);
        for it in items.iter() {
            lo = lo.min(it.1);
            hi = hi.max(it.2);
            clo = clo.min(it.3);
            chi = chi.max(it.3);
        }
        let index = self.nodes.len() as u32;
        self.nodes.push(Node { min: lo, max: hi, first: offset as u32, count: 0, right: 0 });
        // The depth cap keeps the traversal stack bounded whatever the input.
        if items.len() <= LEAF_SIZE || depth >= MAX_DEPTH {
            return self.leaf(index, items.len());
        }
        let split = best_split(items, clo, chi);
        let mid = match split {
            // Splitting must beat testing every primitive of this node.
            Some((_, _, cost))
                if items.len() <= 2 * LEAF_SIZE
                    && cost + TRAVERSAL_COST * area(lo, hi)
                        >= items.len() as f32 * area(lo, hi) =>
            {
                0
            }
            Some((axis, at, _)) => partition(items, |it| it.3[axis] < at),
            None => 0,
        };
        // No useful split (coincident centroids, or a leaf is cheaper): a leaf, or halves when large.
        let mid = if mid == 0 || mid == items.len() {
            if items.len() <= 2 * LEAF_SIZE {
                return self.leaf(index, items.len());
            }
            items.len() / 2
        } else {
            mid
        };
        let (left, right) = items.split_at_mut(mid);
        let l = self.build_node(left, depth + 1);
        let r = self.build_node(right, depth + 1);
        let node = &mut self.nodes[index as usize];
        node.first = l;
        node.right = r;
        index
    }

    /// The nearest hit among `shapes` (the slice the hierarchy was built from) before `t_max`.
    pub fn nearest(&self, shapes: &[Shape], ray: &Ray, t_max: f32) -> Option<(usize, ShapeHit)> {
        let mut best: Option<(usize, ShapeHit)> = None;
        let mut limit = t_max;
        self.walk(ray, &mut limit, |i, limit| {
            if let Some(h) = shapes[i].intersect(ray, *limit) {
                *limit = h.t;
                best = Some((i, h));
            }
            false
        });
        best
    }

    /// Whether any shape blocks the ray before `t_max`.
    pub fn any(&self, shapes: &[Shape], ray: &Ray, t_max: f32) -> bool {
        let mut limit = t_max;
        let mut found = false;
        self.walk(ray, &mut limit, |i, limit| {
            found = shapes[i].intersect(ray, *limit).is_some();
            found
        });
        found
    }

    /// Visits the primitives of every leaf the ray reaches before `limit`, near child first;
    /// `visit` may lower `limit` and returns true to stop.
    fn walk(&self, ray: &Ray, limit: &mut f32, mut visit: impl FnMut(usize, &mut f32) -> bool) {
        if self.nodes.is_empty() {
            return;
        }
        let enters = |n: &Node, limit: f32| {
            let (near, far) = slab(ray, n.min, n.max);
            (near <= far && far > 0.0 && near < limit).then_some(near)
        };
        let mut stack = [0u32; MAX_DEPTH + 2];
        let mut depth = 0usize;
        if enters(&self.nodes[0], *limit).is_none() {
            return;
        }
        stack[0] = 0;
        depth += 1;
        while depth > 0 {
            depth -= 1;
            let node = &self.nodes[stack[depth] as usize];
            if node.count > 0 {
                for k in node.first..node.first + node.count {
                    if visit(self.order[k as usize] as usize, limit) {
                        return;
                    }
                }
                continue;
            }
            let (l, r) = (node.first, node.right);
            let tl = enters(&self.nodes[l as usize], *limit);
            let tr = enters(&self.nodes[r as usize], *limit);
            // Push the far child first so the near one is popped (and can shorten `limit`) first.
            match (tl, tr) {
                (Some(a), Some(b)) => {
                    let (near, far) = if a <= b { (l, r) } else { (r, l) };
                    stack[depth] = far;
                    stack[depth + 1] = near;
                    depth += 2;
                }
                (Some(_), None) => {
                    stack[depth] = l;
                    depth += 1;
                }
                (None, Some(_)) => {
                    stack[depth] = r;
                    depth += 1;
                }
                (None, None) => {}
            }
        }
    }
}

/// Moves the items satisfying `left` to the front; returns how many there are.
fn partition(items: &mut [Item], left: impl Fn(&Item) -> bool) -> usize {
    let mut k = 0;
    for i in 0..items.len() {
        if left(&items[i]) {
            items.swap(i, k);
            k += 1;
        }
    }
    k
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::v3;

    #[test]
    fn nearest_matches_brute_force() {
        let mut shapes = Vec::new();
        for i in 0..300 {
            let f = i as f32;
            let c = v3((f * 7.3) % 20.0 - 10.0, (f * 3.1) % 5.0, (f * 11.7) % 80.0);
            shapes.push(match i % 3 {
                0 => Shape::Box { min: c, max: c + v3(0.5, 1.0, 0.7) },
                1 => Shape::CylinderY { base: c, radius: 0.3, height: 2.0 },
                _ => Shape::Ellipsoid { centre: c, radii: v3(0.6, 0.4, 0.9) },
            });
        }
        let bvh = Bvh::build(&shapes);
        for k in 0..500 {
            let f = k as f32;
            let ray = Ray::new(
                v3(0.0, 1.5, -5.0),
                v3((f * 0.37).sin() * 0.4, (f * 0.11).cos() * 0.1, 1.0),
            );
            let brute = shapes
                .iter()
                .enumerate()
                .filter_map(|(i, s)| s.intersect(&ray, 1e9).map(|h| (i, h.t)))
                .min_by(|a, b| a.1.total_cmp(&b.1));
            let got = bvh.nearest(&shapes, &ray, 1e9).map(|(i, h)| (i, h.t));
            assert_eq!(got, brute, "ray {k}");
            assert_eq!(bvh.any(&shapes, &ray, 1e9), brute.is_some());
        }
    }
}
