//! The limits every input runs under: a counting global allocator that refuses (and reports)
//! any single allocation or live total over [`MEMORY_LIMIT`], and a watchdog thread that
//! reports an input still running after [`TIME_LIMIT`]. Both save the input first, so that a
//! finding that kills the process can still be replayed.

use std::alloc::{GlobalAlloc, Layout, System};
use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering::Relaxed};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

/// 1 GiB: no single allocation and no live total may exceed it.
pub const MEMORY_LIMIT: usize = 1 << 30;
/// No input may run longer.
pub const TIME_LIMIT: Duration = Duration::from_secs(1);

/// Exit statuses of the findings that end the process (a panic is caught and exits 70; a
/// refused allocation that the code does not handle aborts: 134, SIGABRT).
pub const EXIT_PANIC: i32 = 70;
pub const EXIT_HANG: i32 = 71;
/// An allocation over the limit was refused and the code carried on (`try_reserve`).
pub const EXIT_MEMORY: i32 = 72;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);
/// Set while a report is written: its own allocations are not limited.
static REPORTING: AtomicBool = AtomicBool::new(false);
/// Whether the limits apply (only while an input runs, not while seeds are read).
static ARMED: AtomicBool = AtomicBool::new(false);
/// Set when an allocation was refused: a finding even where the code handled the refusal
/// (`try_reserve`) instead of aborting.
static REFUSED: AtomicBool = AtomicBool::new(false);

/// The global allocator of the fuzz binary.
pub struct Counting;

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if !admit(layout.size()) {
            return std::ptr::null_mut();
        }
        let p = unsafe { System.alloc(layout) };
        if p.is_null() {
            LIVE.fetch_sub(layout.size(), Relaxed);
        }
        p
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if !admit(layout.size()) {
            return std::ptr::null_mut();
        }
        let p = unsafe { System.alloc_zeroed(layout) };
        if p.is_null() {
            LIVE.fetch_sub(layout.size(), Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size(), Relaxed);
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let old = layout.size();
        if new_size > old && !admit_growth(old, new_size) {
            return std::ptr::null_mut();
        }
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if p.is_null() {
            if new_size > old {
                LIVE.fetch_sub(new_size - old, Relaxed);
            }
        } else if new_size < old {
            LIVE.fetch_sub(old - new_size, Relaxed);
        }
        p
    }
}

fn admit(size: usize) -> bool {
    admit_growth(0, size)
}

/// Counts `new - old` more bytes live; refuses (and reports) going over the limit.
fn admit_growth(old: usize, new: usize) -> bool {
    let add = new - old;
    let live = LIVE.fetch_add(add, Relaxed) + add;
    PEAK.fetch_max(live, Relaxed);
    let over = new > MEMORY_LIMIT || live > MEMORY_LIMIT;
    if !over || !ARMED.load(Relaxed) || REPORTING.swap(true, Relaxed) {
        return true;
    }
    LIVE.fetch_sub(add, Relaxed);
    REFUSED.store(true, Relaxed);
    let what = if new > MEMORY_LIMIT {
        format!("an allocation of {new} bytes (limit {MEMORY_LIMIT})")
    } else {
        format!("{live} bytes live with this allocation of {new} (limit {MEMORY_LIMIT})")
    };
    report("memory", &what);
    false
}

/// Bytes allocated now, and the most ever live at once (reset by [`reset_peak`]).
pub fn live() -> usize {
    LIVE.load(Relaxed)
}
pub fn peak() -> usize {
    PEAK.load(Relaxed)
}
pub fn reset_peak() {
    PEAK.store(LIVE.load(Relaxed), Relaxed);
}

/// The input now running, where its findings are written, and since when it runs.
struct Current {
    input: Vec<u8>,
    target: &'static str,
    dir: PathBuf,
}
static CURRENT: Mutex<Option<Current>> = Mutex::new(None);
/// Nanoseconds since [`epoch`] at which the running input started; 0 when none runs.
static STARTED: AtomicU64 = AtomicU64::new(0);
static GENERATION: AtomicU64 = AtomicU64::new(0);

fn epoch() -> Instant {
    static E: OnceLock<Instant> = OnceLock::new();
    *E.get_or_init(Instant::now)
}

/// Where findings go and which target runs; starts the watchdog (once).
pub fn init(target: &'static str, dir: PathBuf) {
    *CURRENT.lock().unwrap() = Some(Current {
        input: Vec::new(),
        target,
        dir,
    });
    static WATCHDOG: OnceLock<()> = OnceLock::new();
    WATCHDOG.get_or_init(|| {
        epoch();
        std::thread::spawn(watchdog);
    });
}

/// Runs `f` on `input` under the limits; returns how long it took, and whether an allocation
/// was refused (already reported).
pub fn run<R>(input: &[u8], f: impl FnOnce(&[u8]) -> R) -> (R, Duration, bool) {
    if let Some(c) = CURRENT.lock().unwrap().as_mut() {
        c.input.clear();
        c.input.extend_from_slice(input);
    }
    GENERATION.fetch_add(1, Relaxed);
    let t = Instant::now();
    STARTED.store((t - epoch()).as_nanos().max(1) as u64, Relaxed);
    ARMED.store(true, Relaxed);
    let r = f(input);
    ARMED.store(false, Relaxed);
    STARTED.store(0, Relaxed);
    (r, t.elapsed(), REFUSED.swap(false, Relaxed))
}

fn watchdog() {
    loop {
        std::thread::sleep(Duration::from_millis(50));
        let (generation, started) = (GENERATION.load(Relaxed), STARTED.load(Relaxed));
        if started == 0 {
            continue;
        }
        let running = (Instant::now() - epoch()).saturating_sub(Duration::from_nanos(started));
        if running > TIME_LIMIT && GENERATION.load(Relaxed) == generation {
            let ms = running.as_millis();
            report(
                "hang",
                &format!("still running after {ms} ms (limit 1000 ms)"),
            );
            std::process::exit(EXIT_HANG);
        }
    }
}

/// Writes the running input to `<dir>/<target>-<kind>-<hash>.bin` and prints the finding;
/// returns the file's path. Used by the allocator (from inside an allocation), the watchdog
/// and the panic path alike, so it takes no lock that the running input could hold.
pub fn report(kind: &str, what: &str) -> Option<PathBuf> {
    REPORTING.store(true, Relaxed);
    let saved = CURRENT.try_lock().ok().and_then(|c| {
        let c = c.as_ref()?;
        let path = c
            .dir
            .join(format!("{}-{kind}-{:016x}.bin", c.target, fnv(&c.input)));
        std::fs::create_dir_all(&c.dir).ok()?;
        std::fs::write(&path, &c.input).ok()?;
        Some((path, c.target, c.input.len()))
    });
    let mut err = std::io::stderr().lock();
    let _ = match &saved {
        Some((path, target, len)) => writeln!(
            err,
            "FINDING {target}: {kind}: {what}\n  input ({len} bytes) saved to {}\n  replay: cargo run --profile fuzz -p smirk-fuzz -- --target {target} --replay {}",
            path.display(),
            path.display()
        ),
        None => writeln!(
            err,
            "FINDING: {kind}: {what} (the input could not be saved)"
        ),
    };
    REPORTING.store(false, Relaxed);
    saved.map(|s| s.0)
}

/// FNV-1a: names a finding by its bytes.
pub fn fnv(b: &[u8]) -> u64 {
    b.iter().fold(0xcbf2_9ce4_8422_2325, |h, &c| {
        (h ^ c as u64).wrapping_mul(0x0100_0000_01b3)
    })
}
