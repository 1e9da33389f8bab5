//! Every WGSL file in `shaders/` parses with naga's WGSL front end and validates with
//! `ValidationFlags::all()` (a file the engine only builds with parts appended, as in
//! `kernel!(a + b + .., ..)`, is validated in each composition the engine builds: see
//! `COMPOSED`). Needs no device.
//!
//! naga 30 validates modules that still contain `override` declarations
//! (`Validator::validate` treats them as unresolved), so each file is validated as
//! written. In addition, every entry point is specialised with the override values the
//! engine actually passes (`naga::back::pipeline_constants::process_overrides`, which is
//! what wgpu does before code generation) and the result validated again with
//! `validate_resolved_overrides`, so a `switch` on an override or a dead branch cannot
//! hide an error that only shows for one pipeline.

use naga::valid::{Capabilities, ShaderStages, SubgroupOperationSet, ValidationFlags, Validator};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// Shaders must validate with no capability, except those the engine only builds on
/// devices with the feature behind it: the ones with the subgroup part appended (the
/// subgroup matmul and the EMD auction there; Features::SUBGROUP, which lets compute
/// shaders use every subgroup operation).
fn validator(module: &str) -> Validator {
    if module.contains("part_share8_subgroup.wgsl") {
        let mut v = Validator::new(ValidationFlags::all(), Capabilities::SUBGROUP);
        v.subgroup_stages(ShaderStages::COMPUTE).subgroup_operations(SubgroupOperationSet::all());
        v
    } else {
        Validator::new(ValidationFlags::all(), Capabilities::empty())
    }
}

/// The shaders the engine builds with parts appended (`kernel!(a + b + .., ..)`), as
/// [base, parts..]. A base is validated once per composition; `part_*.wgsl` files only
/// appended.
const COMPOSED: &[&[&str]] = &[
    &["fps.wgsl", "part_sqdist.wgsl"],
    &["ball_query.wgsl", "part_sqdist.wgsl"],
    &["chamfer.wgsl", "part_sqdist.wgsl"],
    &["emd_auction.wgsl", "part_sqdist.wgsl", "part_share8_none.wgsl"],
    &["emd_auction.wgsl", "part_sqdist.wgsl", "part_share8_subgroup.wgsl"],
    &["matmul_sg.wgsl", "part_share8_subgroup.wgsl", "part_uniform_chunks.wgsl", "part_fma8.wgsl"],
    &["bn_layer.wgsl", "part_share8_none.wgsl", "part_uniform_none.wgsl", "part_fma8.wgsl"],
    &["bn_layer.wgsl", "part_share8_subgroup.wgsl", "part_uniform_chunks.wgsl", "part_fma8.wgsl"],
];

fn is_part(file: &str) -> bool {
    file.starts_with("part_")
}

/// The modules the engine builds: (name, source), with composed ones named `a+b+..`.
fn modules() -> BTreeMap<String, String> {
    let files = wgsl_files();
    let mut out = BTreeMap::new();
    for (name, src) in files.iter().filter(|(n, _)| !is_part(n)) {
        let with: Vec<&&[&str]> = COMPOSED.iter().filter(|c| c[0] == name).collect();
        if with.is_empty() {
            out.insert(name.clone(), src.clone());
        }
        for c in with {
            let mut source = src.clone();
            for part in &c[1..] {
                source += files.get(*part).unwrap_or_else(|| panic!("{name} is composed with {part}, not found"));
            }
            out.insert(c.join("+"), source);
        }
    }
    out
}

#[test]
fn every_part_is_appended_somewhere() {
    for name in wgsl_files().keys().filter(|n| is_part(n)) {
        assert!(COMPOSED.iter().any(|c| c[1..].contains(&name.as_str())), "{name} is in no composition");
    }
}

/// Files the engine's kernels are built from; the directory must hold at least these.
const KNOWN: &[&str] = &[
    "adam.wgsl",
    "bn_layer.wgsl",
    "chains.wgsl",
    "columns.wgsl",
    "elementwise.wgsl",
    "matmul.wgsl",
    "matmul_sg.wgsl",
    "noop.wgsl",
    "part_fma8.wgsl",
    "part_share8_none.wgsl",
    "part_share8_subgroup.wgsl",
    "part_sqdist.wgsl",
    "part_uniform_chunks.wgsl",
    "part_uniform_none.wgsl",
    "reduce.wgsl",
];

fn shader_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..").join("shaders")
}

fn wgsl_files() -> BTreeMap<String, String> {
    let dir = shader_dir();
    let mut out = BTreeMap::new();
    for entry in std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("reading {}: {e}", dir.display())) {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "wgsl") && path.is_file() {
            let name = path.file_name().unwrap().to_string_lossy().into_owned();
            let src = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
            out.insert(name, src);
        }
    }
    out
}

fn parse_and_validate(name: &str, src: &str) -> Result<(naga::Module, naga::valid::ModuleInfo), String> {
    let module = naga::front::wgsl::parse_str(src)
        .map_err(|e| format!("{name}: parse error:\n{}", e.emit_to_string_with_path(src, name)))?;
    let info = validator(name)
        .validate(&module)
        .map_err(|e| format!("{name}: validation error:\n{}", e.emit_to_string_with_path(src, name)))?;
    Ok((module, info))
}

#[test]
fn shader_directory_holds_the_known_files() {
    let files = wgsl_files();
    for k in KNOWN {
        assert!(
            files.contains_key(*k),
            "{} has no {k}; found {:?}",
            shader_dir().display(),
            files.keys().collect::<Vec<_>>()
        );
    }
}

#[test]
fn every_shader_parses_and_validates() {
    let files = modules();
    assert!(!files.is_empty(), "no .wgsl files in {}", shader_dir().display());
    let mut failures = Vec::new();
    for (name, src) in &files {
        match parse_and_validate(name, src) {
            Ok((module, _)) => assert!(!module.entry_points.is_empty(), "{name}: no entry points"),
            Err(e) => failures.push(e),
        }
    }
    assert!(failures.is_empty(), "{} shader(s) failed:\n{}", failures.len(), failures.join("\n\n"));
}

/// The override values the engine uses per file (see src/engine/src/ops/*.rs); every
/// combination is specialised for every entry point. Files not listed here (or
/// overrides not named) are specialised with their defaults.
fn override_sets(module: &str) -> Vec<Vec<(&'static str, f64)>> {
    let mut sets = Vec::new();
    match module.split('+').next().unwrap_or(module) {
        "emd_auction.wgsl" => {
            for wg in [8.0, 256.0] {
                for share in [0.0, 1.0] {
                    for private in [0.0, 1.0] {
                        sets.push(vec![("WG", wg), ("SHARE", share), ("PRIV", private)]);
                    }
                }
            }
        }
        "elementwise.wgsl" => {
            for u in 0..=11 {
                for b in 0..=3 {
                    for bc in 0..=3 {
                        for v4 in [0.0, 1.0] {
                            sets.push(vec![
                                ("UNARY", u as f64),
                                ("BINARY", b as f64),
                                ("BROADCAST", bc as f64),
                                ("V4", v4),
                            ]);
                        }
                    }
                }
            }
        }
        "chains.wgsl" => {
            for with_b in [0.0, 1.0] {
                sets.push(vec![("WITH_B", with_b)]);
            }
        }
        "bn_layer.wgsl" => {
            // SHARE only matters with the subgroup part (SHARE_AVAILABLE); WG 8 is the
            // subgroup width there, 64 elsewhere.
            for bits in 0..512u32 {
                sets.push(vec![
                    ("WG", if bits & 1 == 0 { 8.0 } else { 64.0 }),
                    ("SHARE", ((bits >> 1) & 1) as f64),
                    ("BATCH", ((bits >> 2) & 1) as f64),
                    ("DROPOUT", ((bits >> 3) & 1) as f64),
                    ("RB", (2 + 2 * ((bits >> 4) & 1)) as f64),
                    ("TQ", (1 + ((bits >> 5) & 1)) as f64),
                    ("UBO", ((bits >> 6) & 1) as f64),
                    ("UB", (1 + (bits >> 7)) as f64),
                ]);
            }
        }
        "matmul.wgsl" => {
            for bits in 0..16u32 {
                sets.push(vec![
                    ("TA", (bits & 1) as f64),
                    ("TB", ((bits >> 1) & 1) as f64),
                    ("BIAS", ((bits >> 2) & 1) as f64),
                    ("RELU", ((bits >> 3) & 1) as f64),
                ]);
            }
        }
        "matmul_sg.wgsl" => {
            for bits in 0..512u32 {
                sets.push(vec![
                    ("TA", (bits & 1) as f64),
                    ("TB", ((bits >> 1) & 1) as f64),
                    ("BIAS", ((bits >> 2) & 1) as f64),
                    ("RELU", ((bits >> 3) & 1) as f64),
                    ("UBO", ((bits >> 4) & 1) as f64),
                    ("TQ", (1 + ((bits >> 5) & 1)) as f64),
                    ("RB", (2 + 2 * ((bits >> 6) & 1)) as f64),
                    ("UB", (1 + (bits >> 7)) as f64),
                ]);
            }
        }
        _ => sets.push(Vec::new()),
    }
    sets
}

#[test]
fn every_entry_point_validates_with_overrides_resolved() {
    let files = modules();
    let mut failures = Vec::new();
    let mut checked = 0;
    for (name, src) in &files {
        let Ok((module, info)) = parse_and_validate(name, src) else {
            continue; // reported by every_shader_parses_and_validates
        };
        for set in override_sets(name) {
            let mut constants = naga::back::PipelineConstants::default();
            for (k, v) in &set {
                if module.overrides.iter().any(|(_, o)| o.name.as_deref() == Some(*k)) {
                    constants.insert(k.to_string(), *v);
                }
            }
            for ep in &module.entry_points {
                let what = format!("{name}::{} with {set:?}", ep.name);
                match naga::back::pipeline_constants::process_overrides(
                    &module,
                    &info,
                    Some((ep.stage, &ep.name)),
                    &constants,
                ) {
                    Ok((resolved, _)) => {
                        if let Err(e) = validator(name).validate_resolved_overrides(&resolved) {
                            failures
                                .push(format!("{what}: validation error:\n{}", e.emit_to_string_with_path(src, name)));
                        }
                    }
                    Err(e) => failures.push(format!("{what}: override processing failed: {e}")),
                }
                checked += 1;
            }
        }
    }
    assert!(checked > 0, "nothing was checked");
    assert!(failures.is_empty(), "{} specialisation(s) failed:\n{}", failures.len(), failures.join("\n\n"));
}

/// On llvmpipe the device reads every kernel's parameters from a storage buffer
/// (`device::params_as_storage`) and drops the distance part's contraction guard
/// (`device::unguarded_sqdist`): each module must declare binding 0 in the one form
/// that rewrite knows, every module with the distance part its guard in the one form
/// that one knows, and both must validate after the rewrites.
#[test]
fn every_shader_validates_with_parameters_in_storage() {
    use logan_engine::device::{params_as_storage, unguarded_sqdist, PARAMS_UNIFORM, SQDIST_GUARDED};
    let mut failures = Vec::new();
    for (name, src) in &modules() {
        if !src.contains(PARAMS_UNIFORM) {
            failures.push(format!("{name}: binding 0 is not declared as `{PARAMS_UNIFORM}`"));
            continue;
        }
        if src.contains("fn sqdist(") && !src.contains(SQDIST_GUARDED) {
            failures.push(format!("{name}: the distance part does not declare `{SQDIST_GUARDED}`"));
            continue;
        }
        let storage = unguarded_sqdist(&params_as_storage(src));
        assert!(!storage.contains(PARAMS_UNIFORM) && storage.contains("var<storage, read> p: Params"), "{name}");
        assert!(!storage.contains(SQDIST_GUARDED), "{name}");
        if let Err(e) = parse_and_validate(name, &storage) {
            failures.push(e);
        }
    }
    assert!(failures.is_empty(), "{} shader(s) failed:\n{}", failures.len(), failures.join("\n\n"));
}
