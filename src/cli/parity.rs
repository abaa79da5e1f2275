//! `d2viz parity`: the parity checks of `tests/parity*.rs` from the binary, for machines
//! without cargo (`scripts/gpu-check.sh`); and the hidden `pack-fixture` that made the packed
//! fixtures and hub recipes from upstream's files.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};

use crate::backend::gpu::{KernelStyle, force_kernels};
use crate::engine::{BackendChoice, Engine};
use crate::parity::{Manifest, RECIPE, Recipe, Set, pack};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Fixture folders holding a `parity.json` (e.g. tests/fixtures/public tests/fixtures/extra).
    #[arg(long, required = true, num_args = 1..)]
    pub fixtures: Vec<PathBuf>,
    #[arg(long, value_enum, default_value = "cpu")]
    pub backend: BackendChoice,
    /// GPU kernel style instead of the adapter's choice.
    #[arg(long, value_enum)]
    pub kernels: Option<KernelStyle>,
    /// Only the checkpoints whose name contains this (e.g. `.pth`).
    #[arg(long)]
    pub models: Option<String>,
    #[command(flatten)]
    pub cpu: super::args::CpuArgs,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    force_kernels(args.kernels);
    let cache = std::env::temp_dir().join(format!("d2viz-parity-{}", std::process::id()));
    let result = run_all(&args, &cache);
    let _ = std::fs::remove_dir_all(&cache);
    result
}

fn run_all(args: &Args, cache: &Path) -> anyhow::Result<()> {
    let (mut passed, mut failed) = (0, 0);
    for dir in &args.fixtures {
        let manifest = Manifest::open(dir)?;
        for case in &manifest.cases {
            for model in case.models.iter().filter(|m| args.models.as_ref().is_none_or(|f| m.contains(f.as_str()))) {
                let path = manifest.model_path(model, cache)?;
                let start = Instant::now();
                let engine = Engine::load_with(&path.to_string_lossy(), args.backend, &args.cpu.options()).with_context(|| format!("loading {model}"))?;
                let check = manifest.check(case, &engine).with_context(|| format!("{} with {model}", case.fixture))?;
                let worst = check.worst.as_ref().map_or(String::new(), |(n, w)| format!(", closest {n} at {:.0}% of its tolerance", 100.0 * w));
                let status = if check.passed() { "ok  " } else { "FAIL" };
                println!(
                    "{status} {}/{} with {model} on {}: {} tensors{worst} ({:.1} s)",
                    dir.display(),
                    case.fixture,
                    engine.description(),
                    check.checked,
                    start.elapsed().as_secs_f64()
                );
                for f in check.failures.iter().take(20) {
                    println!("     {f}");
                }
                if check.passed() {
                    passed += 1;
                } else {
                    failed += 1;
                }
            }
        }
    }
    println!("parity: {passed} passed, {failed} failed");
    if failed > 0 {
        bail!("{failed} parity checks failed");
    }
    if passed == 0 {
        bail!("no parity check ran (check --fixtures and --models)");
    }
    Ok(())
}

#[derive(clap::Args, Debug)]
pub struct PackArgs {
    /// Which set's tolerances to store the tensors for.
    #[arg(long, value_enum)]
    pub set: Option<Set>,
    /// With --set: an upstream fixture (plain safetensors). With --from: upstream's hub `model.safetensors`.
    pub input: PathBuf,
    /// The packed fixture (`.d2fx`), or with --from the hub folder to write the recipe into.
    pub out: PathBuf,
    /// Write a hub recipe instead: the `.pth` holding the same weights, relative to `out`.
    #[arg(long)]
    pub from: Option<String>,
}

pub fn pack(args: PackArgs) -> anyhow::Result<()> {
    if let Some(from) = &args.from {
        return recipe(&args.input, &args.out, from);
    }
    let Some(set) = args.set else { bail!("pack-fixture needs --set (a fixture) or --from (a hub recipe)") };
    let bytes = std::fs::read(&args.input).with_context(|| format!("reading {}", args.input.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).with_context(|| format!("{}", args.input.display()))?;
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes)?;
    let meta = header.metadata().clone().unwrap_or_default();
    let mut inputs = Vec::new();
    let mut names: Vec<String> = st.names().into_iter().map(str::to_string).collect();
    names.sort();
    for name in &names {
        let v = st.tensor(name)?;
        let values = match v.dtype() {
            safetensors::Dtype::F32 => pack::Values::F32(v.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()),
            safetensors::Dtype::I32 => pack::Values::I32(v.data().chunks_exact(4).map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()),
            other => bail!("`{name}`: dtype {other:?} is not packed"),
        };
        let tolerance = crate::parity::tolerance(set, name).map(|(a, r)| (a as f64, r as f64));
        inputs.push(pack::Input { name, shape: v.shape().to_vec(), values, tolerance });
    }
    let packed = pack::pack(&inputs, &meta)?;
    // what the checks will read must be what was packed, to the stated precision
    let back = pack::Packed::from_bytes(&packed)?;
    for input in &inputs {
        let t = &back.tensors[input.name];
        let exact = match (&input.values, &t.values) {
            (pack::Values::I32(a), pack::Values::I32(b)) => a == b,
            (pack::Values::F32(a), pack::Values::F32(b)) if t.rho == 0.0 => a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()),
            (pack::Values::F32(_), pack::Values::F32(_)) => t.rho <= pack::MAX_RHO,
            _ => false,
        };
        if !exact {
            bail!("`{}` did not survive packing", input.name);
        }
    }
    std::fs::write(&args.out, &packed).with_context(|| format!("writing {}", args.out.display()))?;
    eprintln!("{}: {} bytes → {} bytes", args.out.display(), bytes.len(), packed.len());
    Ok(())
}

fn recipe(upstream: &Path, hub_dir: &Path, from: &str) -> anyhow::Result<()> {
    let bytes = std::fs::read(upstream).with_context(|| format!("reading {}", upstream.display()))?;
    let n = u64::from_le_bytes(bytes.get(..8).context("too short")?.try_into()?) as usize;
    let header = std::str::from_utf8(bytes.get(8..8 + n).context("header past the end")?)?.to_string();
    let recipe = Recipe { from: from.to_string(), len: bytes.len() as u64, crc32: crc32fast::hash(&bytes), header };
    let ckpt = crate::checkpoint::open(&hub_dir.join(from).to_string_lossy())?;
    if crate::parity::rebuild_safetensors(&recipe.header, &ckpt)? != bytes {
        bail!("{} is not rebuilt byte for byte from {from}", upstream.display());
    }
    let out = hub_dir.join(RECIPE);
    std::fs::write(&out, serde_json::to_string_pretty(&recipe)?)?;
    eprintln!("{}: rebuilds {} bytes from {from}", out.display(), recipe.len);
    Ok(())
}
