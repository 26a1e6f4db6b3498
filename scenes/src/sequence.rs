//! A driving sequence: from one seed, the street, the light and the recording car's motion
//! (speed, lane, per-sequence pitch / roll / yaw of the rig, a little sway and bounce per frame).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::camera::{Intrinsics, Pose, CAMERA_HEIGHT};
use crate::lidar::{self, LidarSpec};
use crate::look::Look;
use crate::math::{v3, Vec3};
use crate::render::{render, Frame, RenderOptions};
use crate::street::{District, Ego, Street};

/// KITTI records at 10 Hz; speeds are given per frame.
pub const FRAME_RATE: f32 = 10.0;
/// How far ahead of the camera geometry is kept (beyond it, haze and the depth cap hide it).
const VIEW_AHEAD: f32 = 400.0;
/// Where the velodyne sits in camera coordinates: 8 cm above the camera (1.73 m above the
/// road). No offset along the optical axis: Monodepth2 takes the velodyne `x` as the depth, and
/// with this mount that is exactly the camera depth the dense maps hold.
pub const VELODYNE_OFFSET: Vec3 = v3(0.0, -0.08, 0.0);

/// The recording car's motion and rig attitude.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Motion {
    pub start_z: f32,
    pub lane_x: f32,
    /// Metres per frame.
    pub speed: f32,
    /// Radians: the rig's mounting attitude relative to the road.
    pub pitch: f32,
    pub roll: f32,
    pub yaw: f32,
    /// Lateral sway (m) and its period (frames); pitch bounce (rad) and its period.
    pub sway: (f32, f32),
    pub bounce: (f32, f32),
    pub phase: f32,
}

impl Motion {
    pub fn pose(&self, frame: u32) -> Pose {
        let f = frame as f32;
        let tau = std::f32::consts::TAU;
        let sway = self.sway.0 * (tau * f / self.sway.1 + self.phase).sin();
        // The heading follows the sway's slope, as a car drifting in its lane does.
        let heading = self.sway.0 * tau / self.sway.1 * (tau * f / self.sway.1 + self.phase).cos()
            / self.speed.max(0.1);
        let bounce = self.bounce.0 * (tau * f / self.bounce.1 + 2.0 * self.phase).sin();
        let origin = v3(self.lane_x + sway, CAMERA_HEIGHT, self.start_z + self.speed * f);
        Pose::new(origin, self.yaw + heading, self.pitch + bounce, self.roll)
    }
}

/// Everything drawn from one sequence seed.
pub struct Sequence {
    pub seed: u64,
    pub frames: u32,
    pub district: District,
    pub street: Street,
    pub look: Look,
    pub motion: Motion,
}

/// A rendered frame with its velodyne scan.
pub struct Capture {
    pub frame: Frame,
    pub velodyne: Vec<[f32; 4]>,
}

impl Sequence {
    pub fn generate(seed: u64, frames: u32) -> Sequence {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let district = match rng.gen_range(0..10) {
            0..=3 => District::Urban,
            4..=7 => District::Residential,
            _ => District::Suburban,
        };
        let speed = rng.gen_range(0.5..1.5);
        let start_z = 0.0;
        // Which right-hand lane to drive in, as a fraction (the number of lanes comes with the road).
        let lane_pick: f32 = rng.gen();
        let deg = |d: f32| d.to_radians();
        let mut motion = Motion {
            start_z,
            lane_x: 0.0,
            speed,
            pitch: deg(rng.gen_range(-1.0..1.0)),
            roll: deg(rng.gen_range(-0.6..0.6)),
            yaw: deg(rng.gen_range(-1.5..1.5)),
            sway: (rng.gen_range(0.0..0.25), rng.gen_range(40.0..120.0)),
            bounce: (deg(rng.gen_range(0.0..0.25)), rng.gen_range(6.0..20.0)),
            phase: rng.gen_range(0.0..std::f32::consts::TAU),
        };
        let look = draw_look(&mut rng);
        let travel = speed * frames as f32;
        let span = (start_z - 40.0, start_z + travel + VIEW_AHEAD);
        let lateral = rng.gen_range(-0.2..0.2);
        let street = Street::generate(&mut rng, district, span, |road| {
            // One of the right-hand lanes.
            let lanes = road.lanes_per_direction;
            let lane = ((lane_pick * lanes as f32) as u32).min(lanes - 1);
            Ego { start_z, lane_x: road.lane_centre(lane) + lateral, speed, frames }
        });
        motion.lane_x = street.ego.lane_x;
        Sequence { seed, frames, district, street, look, motion }
    }

    /// Renders frame `index` (0-based) with its velodyne scan.
    pub fn capture(
        &self,
        index: u32,
        k: &Intrinsics,
        opts: &RenderOptions,
        lidar_spec: &LidarSpec,
    ) -> Capture {
        let pose = self.motion.pose(index);
        let z = pose.origin.z;
        let scene = self.street.scene_at(index, (z - 5.0, z + VIEW_AHEAD));
        let frame_seed = crate::noise::hash32(
            (self.seed as u32) ^ crate::noise::hash32(index).wrapping_add((self.seed >> 32) as u32),
        );
        let frame = render(&scene, &self.look, k, &pose, opts, frame_seed);
        let velodyne = lidar::scan(&scene, &pose.offset(VELODYNE_OFFSET), lidar_spec);
        Capture { frame, velodyne }
    }
}

/// Sun, sky and camera response of a sequence: clear, hazy or overcast, morning to noon light.
fn draw_look(rng: &mut ChaCha8Rng) -> Look {
    let overcast = rng.gen_bool(0.25);
    let elevation = rng.gen_range(10.0_f32..65.0).to_radians();
    let azimuth = rng.gen_range(0.0..std::f32::consts::TAU);
    let sun_dir =
        v3(elevation.cos() * azimuth.sin(), elevation.sin(), elevation.cos() * azimuth.cos());
    // Low sun is warmer and weaker.
    let warm = 1.0 - (elevation / 65f32.to_radians()).min(1.0);
    let sun_colour = v3(1.0, 0.93 - 0.18 * warm, 0.85 - 0.35 * warm);
    let (sun, ambient, zenith, horizon) = if overcast {
        let grey = rng.gen_range(0.55..0.85);
        (
            sun_colour * rng.gen_range(0.05..0.2),
            rng.gen_range(1.1..1.5),
            v3(grey, grey, grey * 1.03),
            v3(grey, grey, grey) * 1.1,
        )
    } else {
        let blue = rng.gen_range(0.0..1.0);
        let zenith = v3(0.12, 0.25, 0.6).lerp(v3(0.3, 0.42, 0.65), blue);
        let horizon = v3(0.6, 0.68, 0.78).lerp(v3(0.75, 0.72, 0.68), warm * 0.6);
        (sun_colour * rng.gen_range(1.8..3.2), rng.gen_range(0.5..0.9), zenith, horizon)
    };
    Look {
        sun_dir,
        sun,
        zenith,
        horizon,
        ambient,
        clouds: if overcast {
            1.0
        } else if rng.gen_bool(0.6) {
            rng.gen_range(0.05..0.6)
        } else {
            0.0
        },
        overcast,
        haze_distance: rng.gen_range(400.0..3000.0),
        exposure: rng.gen_range(0.75..1.35),
        white_balance: v3(rng.gen_range(0.9..1.1), 1.0, rng.gen_range(0.9..1.1)),
        noise: rng.gen_range(0.5..2.5),
        vignette: rng.gen_range(0.0..0.5),
        seed: rng.gen(),
    }
}

/// For the manifest: the sequence's drawn parameters.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SequenceSummary {
    pub district: District,
    pub lanes_per_direction: u32,
    pub lane_width: f32,
    pub parking: (f32, f32),
    pub cross_streets: usize,
    pub static_primitives: usize,
    pub moving_objects: usize,
    pub motion: Motion,
    pub look: Look,
}

impl Sequence {
    pub fn summary(&self) -> SequenceSummary {
        let (statics, movers) = self.street.counts();
        SequenceSummary {
            district: self.district,
            lanes_per_direction: self.street.road.lanes_per_direction,
            lane_width: self.street.road.lane_width,
            parking: self.street.road.parking,
            cross_streets: self.street.road.cross_streets.len(),
            static_primitives: statics,
            moving_objects: movers,
            motion: self.motion,
            look: self.look,
        }
    }
}
