//! Renders one frame of each of the first N sequences of a seed, with its depth map below it,
//! into one PNG: a quick look at what the generator makes.
//!
//! target/release/examples/contact_sheet OUT.png [SEQUENCES] [SEED] [FRAME] [WxH]
//! (built by `cargo build --release --workspace --all-targets`).

use edge_depth_scenes::dataset::{sequence_seed, DatasetConfig, Split};
use edge_depth_scenes::sequence::Sequence;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let out = args.get(1).ok_or("usage: contact_sheet OUT.png [SEQUENCES] [SEED] [FRAME] [WxH]")?;
    let n: u32 = args.get(2).map_or(Ok(8), |s| s.parse())?;
    let seed: u64 = args.get(3).map_or(Ok(1), |s| s.parse())?;
    let frame: u32 = args.get(4).map_or(Ok(0), |s| s.parse())?;
    let mut cfg = DatasetConfig { seed, ..DatasetConfig::default() };
    if let Some((w, h)) = args.get(5).and_then(|s| s.split_once('x')) {
        (cfg.width, cfg.height) = (w.parse()?, h.parse()?);
    }
    let k = cfg.intrinsics();
    let (w, h) = (k.width, k.height);
    let cols = 2usize;
    let rows = (n as usize).div_ceil(cols);
    let mut sheet = image::RgbImage::new((w * cols) as u32, (2 * h * rows) as u32);
    let start = std::time::Instant::now();
    for i in 0..n {
        let seq = Sequence::generate(sequence_seed(seed, Split::Train, i), frame + 1);
        let cap = seq.capture(frame, &k, &cfg.render, &cfg.lidar);
        let (ox, oy) = ((i as usize % cols) * w, (i as usize / cols) * 2 * h);
        for y in 0..h {
            for x in 0..w {
                let p = &cap.frame.rgb[(y * w + x) * 3..(y * w + x) * 3 + 3];
                sheet.put_pixel((ox + x) as u32, (oy + y) as u32, image::Rgb([p[0], p[1], p[2]]));
                let d = cap.frame.depth[y * w + x];
                // Inverse depth, bright = near; black = no depth (sky).
                let v = if d > 0.0 { (255.0 * (2.0 / d).min(1.0).sqrt()) as u8 } else { 0 };
                sheet.put_pixel((ox + x) as u32, (oy + h + y) as u32, image::Rgb([v, v, v]));
            }
        }
        eprintln!(
            "sequence {i}: {:?}, {} static primitives, {} velodyne points",
            seq.district,
            seq.street.counts().0,
            cap.velodyne.len()
        );
    }
    eprintln!("{n} frames in {:.2} s", start.elapsed().as_secs_f64());
    sheet.save(out)?;
    Ok(())
}
