//! Fuzzes smirk's loaders on stable Rust: a mutation loop over seed corpora of real and made
//! files, every input run under a 1 GiB allocation limit and a 1 s time limit
//! (`guard`), panics caught. `scripts/fuzz.sh` runs every target; `docs/fuzzing.md` has the
//! figures and what was found.
//!
//! Why a loop of our own rather than a fuzzing crate: cargo-fuzz and libFuzzer's coverage
//! feedback need nightly (`-Z sanitizer`), cargo-afl needs AFL++'s instrumentation, and
//! bolero without them falls back to its random engine, which replays a corpus once and then
//! generates inputs from scratch — it never mutates the corpus, and random bytes do not get
//! past a loader's magic numbers. What finds bugs in loaders is mutating real files (AFL's
//! havoc: flips, interesting lengths, truncations, splices), which is small enough to write
//! (`mutate`). Without coverage instrumentation the feedback is the outcome itself: an input
//! whose error message (numbers blanked) no input gave before reached new code, and joins the
//! corpus.

mod guard;
mod mutate;
mod seeds;
mod structure;
mod targets;

use std::collections::HashSet;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use clap::Parser;

use mutate::{Mutator, Rng};
use targets::{Outcome, TARGETS, Target};

#[global_allocator]
static ALLOC: guard::Counting = guard::Counting;

#[derive(Parser)]
#[command(about = "Fuzz smirk's loaders (stable Rust, no libFuzzer)")]
struct Args {
    /// The loader to fuzz (see --list), or `all` for each in turn.
    #[arg(long, default_value = "all")]
    target: String,
    /// Stop after this many seconds (per target); 30 when neither limit is given.
    #[arg(long)]
    seconds: Option<f64>,
    /// Stop after this many inputs (per target).
    #[arg(long)]
    inputs: Option<u64>,
    /// Random seed of the mutations (default: from the clock; printed, so a run repeats).
    #[arg(long)]
    seed: Option<u64>,
    /// Longest input, and the size real seeds are cut down to.
    #[arg(long, default_value_t = 64 << 10)]
    max_len: usize,
    /// The shared fixtures (default: $SMIRK_SHARED, else ../shared beside the repository).
    #[arg(long)]
    shared: Option<PathBuf>,
    /// Where findings are saved (default: fuzz/findings).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Run the target on these files once each (a saved finding, say) and report.
    #[arg(long, num_args = 1..)]
    replay: Vec<PathBuf>,
    /// Shrink a saved finding to a smaller input that fails the same way (`FILE.min`).
    #[arg(long)]
    minimize: Option<PathBuf>,
    /// Write the target's seeds to this folder and stop.
    #[arg(long)]
    dump_seeds: Option<PathBuf>,
    /// Print each new outcome class as it is found (to see what the feedback sees).
    #[arg(long)]
    classes: bool,
    /// List the targets.
    #[arg(long)]
    list: bool,
}

fn repo() -> PathBuf {
    let r = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    r.canonicalize().unwrap_or(r)
}

fn main() -> ExitCode {
    let args = Args::parse();
    if args.list {
        for t in TARGETS {
            println!("{:8} {}", t.name, t.about);
        }
        return ExitCode::SUCCESS;
    }
    let chosen: Vec<&'static Target> = if args.target == "all" {
        TARGETS.iter().collect()
    } else {
        match targets::find(&args.target) {
            Some(t) => vec![t],
            None => {
                eprintln!("unknown target {:?}; --list shows them", args.target);
                return ExitCode::from(2);
            }
        }
    };
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| repo().join("fuzz/findings"));
    std::panic::set_hook(Box::new(|info| {
        *PANIC.lock().unwrap_or_else(|e| e.into_inner()) = info.to_string();
    }));
    if let Some(file) = &args.minimize {
        return minimize(chosen[0], file, &out);
    }
    if !args.replay.is_empty() {
        return replay(chosen[0], &args.replay, &out);
    }
    let shared = args
        .shared
        .clone()
        .or_else(|| std::env::var_os("SMIRK_SHARED").map(PathBuf::from))
        .unwrap_or_else(|| repo().join("../shared"));
    let shared = shared.is_dir().then_some(shared);
    if shared.is_none() {
        eprintln!("no shared fixtures found: fuzzing from the made seeds only");
    }
    let seed = args.seed.unwrap_or_else(|| {
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(1, |d| d.as_nanos() as u64)
    });
    let seconds = match (args.seconds, args.inputs) {
        (None, None) => Some(30.0),
        (s, _) => s,
    };
    let limits = Limits {
        time: seconds.map(Duration::from_secs_f64),
        inputs: args.inputs.unwrap_or(u64::MAX),
        max_len: args.max_len,
        print_classes: args.classes,
        out: out.clone(),
    };
    for t in chosen {
        let real = seeds::Real {
            shared: shared.as_deref(),
            repo: &repo(),
            cap: args.max_len,
        };
        let corpus = seeds::for_target(t.name, &real);
        if let Some(dir) = &args.dump_seeds {
            let dir = dir.join(t.name);
            std::fs::create_dir_all(&dir).expect("create the seed folder");
            for (i, s) in corpus.iter().enumerate() {
                let name: String = s
                    .name
                    .chars()
                    .map(|c| {
                        if c.is_ascii_alphanumeric() || c == '.' {
                            c
                        } else {
                            '_'
                        }
                    })
                    .collect();
                std::fs::write(dir.join(format!("{i:03}-{name}")), &s.bytes).expect("write a seed");
            }
            println!(
                "{}: {} seeds written to {}",
                t.name,
                corpus.len(),
                dir.display()
            );
            continue;
        }
        guard::init(t.name, out.clone());
        if let Err(code) = fuzz(t, corpus, seed, &limits) {
            return ExitCode::from(code as u8);
        }
    }
    ExitCode::SUCCESS
}

/// The last panic's message and place (the hook keeps it instead of printing it).
static PANIC: Mutex<String> = Mutex::new(String::new());

struct Limits {
    time: Option<Duration>,
    inputs: u64,
    max_len: usize,
    print_classes: bool,
    out: PathBuf,
}

/// Runs one input under the limits; a finding is reported (and its input saved) and ends
/// the process with its exit status.
fn run_one(t: &Target, input: &[u8]) -> Result<(Outcome, Duration), i32> {
    let (r, dt, refused) = guard::run(input, |b| catch_unwind(AssertUnwindSafe(|| (t.run)(b))));
    match r {
        _ if refused => Err(guard::EXIT_MEMORY),
        Err(_) => {
            let msg = PANIC.lock().unwrap_or_else(|e| e.into_inner()).clone();
            guard::report("panic", &msg);
            Err(guard::EXIT_PANIC)
        }
        Ok(o) => Ok((o, dt)),
    }
}

fn fuzz(t: &Target, seeds: Vec<seeds::Seed>, seed: u64, limits: &Limits) -> Result<(), i32> {
    let n_seeds = seeds.len();
    println!(
        "{}: {n_seeds} seeds ({} bytes), rng seed {seed}",
        t.name,
        seeds.iter().map(|s| s.bytes.len()).sum::<usize>()
    );
    let mut corpus: Vec<Vec<u8>> = Vec::new();
    let mut classes = HashSet::new();
    let mut slowest = (Duration::ZERO, String::new());
    let mut slowest_input = Vec::new();
    guard::reset_peak();
    let base = guard::live();
    // Every seed as it is first.
    for s in &seeds {
        let (o, dt) = run_one(t, &s.bytes)?;
        classes.insert(guard::fnv(o.class().as_bytes()));
        if dt > slowest.0 {
            slowest = (dt, s.name.clone());
            slowest_input.clone_from(&s.bytes);
        }
    }
    corpus.extend(seeds.into_iter().map(|s| s.bytes));
    if corpus.is_empty() {
        corpus.push(Vec::new());
    }
    let m = Mutator {
        dictionary: t.dictionary,
        max_len: limits.max_len,
    };
    let inner = Mutator {
        dictionary: t.inner,
        max_len: limits.max_len,
    };
    let mut rng = Rng::new(seed ^ guard::fnv(t.name.as_bytes()));
    let mut weights = Weights::new(&corpus);
    let (start, mut n, mut input) = (Instant::now(), 0u64, Vec::new());
    while n < limits.inputs && limits.time.is_none_or(|l| start.elapsed() < l) {
        let i = weights.pick(&mut rng);
        let j = rng.below(corpus.len());
        let aware = t.structure != structure::Structure::Bytes && rng.chance(2);
        if !(aware
            && structure::mutate(
                t.structure,
                &m,
                &inner,
                &mut rng,
                &corpus[i],
                &corpus[j],
                &mut input,
            ))
        {
            m.mutate(&mut rng, &corpus[i], &corpus[j], &mut input);
        }
        let (o, dt) = run_one(t, &input)?;
        n += 1;
        if dt > slowest.0 {
            slowest = (dt, format!("input {n}"));
            slowest_input.clone_from(&input);
        }
        let class = o.class();
        if classes.insert(guard::fnv(class.as_bytes())) && corpus.len() < 4096 {
            if limits.print_classes {
                eprintln!("class {}: {class}", classes.len());
            }
            corpus.push(input.clone());
            weights = Weights::new(&corpus);
        }
    }
    let secs = start.elapsed().as_secs_f64();
    // An input over a tenth of the limit is kept to look at (not a finding).
    if slowest.0 > guard::TIME_LIMIT / 10 {
        let path = limits.out.join(format!("{}-slowest.bin", t.name));
        if std::fs::create_dir_all(&limits.out).is_ok()
            && std::fs::write(&path, &slowest_input).is_ok()
        {
            slowest.1 = format!("{}, saved to {}", slowest.1, path.display());
        }
    }
    println!(
        "{}: {n} inputs in {secs:.1} s ({:.0} inputs/s); {} outcome classes, corpus {n_seeds} seeds + {} found; peak {:.1} MiB live; slowest {:.1} ms ({}); no findings",
        t.name,
        n as f64 / secs.max(1e-9),
        classes.len(),
        corpus.len() - n_seeds,
        guard::peak().saturating_sub(base) as f64 / (1 << 20) as f64,
        slowest.0.as_secs_f64() * 1e3,
        slowest.1,
    );
    Ok(())
}

/// Picks corpus entries with weight 1 up to 1 KiB and in inverse proportion to size beyond:
/// large seeds keep their place without slowing every run down.
struct Weights(Vec<f64>);

impl Weights {
    fn new(corpus: &[Vec<u8>]) -> Self {
        let mut acc = 0.0;
        Weights(
            corpus
                .iter()
                .map(|c| {
                    acc += 1024.0 / (c.len().max(1024) as f64);
                    acc
                })
                .collect(),
        )
    }
    fn pick(&self, rng: &mut Rng) -> usize {
        let total = *self.0.last().unwrap_or(&1.0);
        let x = (rng.u64() >> 11) as f64 / (1u64 << 53) as f64 * total;
        self.0.partition_point(|&c| c <= x).min(self.0.len() - 1)
    }
}

fn replay(t: &'static Target, files: &[PathBuf], out: &Path) -> ExitCode {
    guard::init(t.name, out.to_path_buf());
    for f in files {
        let Ok(bytes) = std::fs::read(f) else {
            eprintln!("{}: cannot read", f.display());
            return ExitCode::from(2);
        };
        match run_one(t, &bytes) {
            Ok((Outcome::Ok(s), dt)) => println!("{}: ok ({s}) in {dt:?}", f.display()),
            Ok((Outcome::Err(e), dt)) => println!("{}: error in {dt:?}: {e}", f.display()),
            Err(code) => return ExitCode::from(code as u8),
        }
    }
    ExitCode::SUCCESS
}

/// How a replay of `file` in a child process ends (a finding's exit status, or 0).
fn replay_status(t: &Target, file: &Path, out: &Path) -> i32 {
    use std::os::unix::process::ExitStatusExt;
    let exe = std::env::current_exe().expect("the fuzz binary's path");
    let status = std::process::Command::new(exe)
        .args(["--target", t.name, "--replay"])
        .arg(file)
        .arg("--out")
        .arg(out.join("minimize"))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .expect("the fuzz binary runs");
    status
        .code()
        .unwrap_or_else(|| 128 + status.signal().unwrap_or(0))
}

/// Removes ever smaller blocks of a finding while a replay still fails the same way.
fn minimize(t: &'static Target, file: &Path, out: &Path) -> ExitCode {
    let Ok(mut best) = std::fs::read(file) else {
        eprintln!("{}: cannot read", file.display());
        return ExitCode::from(2);
    };
    std::fs::create_dir_all(out).ok();
    let trial = out.join(format!("{}-minimize.bin", t.name));
    let fails = |b: &[u8]| {
        std::fs::write(&trial, b).expect("write a trial input");
        replay_status(t, &trial, out)
    };
    let want = fails(&best);
    if want == 0 {
        eprintln!("{}: replays without a finding", file.display());
        return ExitCode::from(1);
    }
    let mut chunk = best.len().div_ceil(2).max(1);
    loop {
        let mut at = 0;
        while at < best.len() {
            let cand = [&best[..at], &best[(at + chunk).min(best.len())..]].concat();
            if fails(&cand) == want {
                best = cand;
            } else {
                at += chunk;
            }
        }
        if chunk == 1 {
            break;
        }
        chunk = chunk.div_ceil(2);
    }
    let min = file.with_extension("min");
    std::fs::write(&min, &best).expect("write the minimised input");
    std::fs::remove_file(&trial).ok();
    println!(
        "{} bytes (from {}), exit {want}: {}",
        best.len(),
        file.metadata().map_or(0, |m| m.len()),
        min.display()
    );
    let hex: String = best.iter().map(|b| format!("{b:02x}")).collect();
    println!("{hex}");
    ExitCode::SUCCESS
}
