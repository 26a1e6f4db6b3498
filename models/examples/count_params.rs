//! Parameters per top-level block of a configuration (a development aid for `info`'s totals).
fn main() -> Result<(), Box<dyn std::error::Error>> {
    let name = std::env::args().nth(1).unwrap_or_else(|| "hybrid".into());
    let cfg = edge_depth_models::Config::preset(&name)?;
    let built = edge_depth_models::build(&cfg, edge_depth_models::Weights::recording(0), "seed:0")?;
    let mut groups: std::collections::BTreeMap<String, usize> = Default::default();
    for (k, s, _) in &built.recorded {
        let parts: Vec<&str> = k.split('.').collect();
        let key = match parts[0] {
            "pretrained" if parts.len() > 3 && parts[2] == "blocks" => {
                "pretrained.model.blocks".to_string()
            }
            "pretrained"
                if parts.len() > 4 && parts[2] == "patch_embed" && parts[3] == "backbone" =>
            {
                format!("backbone.{}", parts.get(5).unwrap_or(&""))
            }
            _ => parts[..parts.len().min(2)].join("."),
        };
        *groups.entry(key).or_default() += s.iter().product::<usize>();
    }
    for (k, n) in &groups {
        println!("{k:<40} {:>10.3}M", *n as f64 / 1e6);
    }
    println!(
        "total recorded {:.3}M, graph {:.3}M, {:.2} GFLOPs",
        groups.values().sum::<usize>() as f64 / 1e6,
        built.counts.parameters as f64 / 1e6,
        built.counts.gflops()
    );
    Ok(())
}
