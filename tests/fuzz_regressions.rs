//! Regression tests for what fuzzing the loaders found (`fuzz/`, `docs/fuzzing.md`): each
//! input as the fuzzer minimised it, or built here where a reading of the code found it and
//! the fuzzer's `--replay` confirmed it. Each would fail without its fix: the counting
//! allocator below measures the largest single allocation and the most live at once.

#![cfg(not(target_arch = "wasm32"))]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::io::Write;

use smirk::io::{ArrayData, NdArray};
use smirk::io::{loads, read_checkpoint, read_npz, write_npy};
use smirk::model::bundle::{Bundle, Storage};

/// Counts this thread's allocations (tests run on threads of their own).
struct Counting;

thread_local! {
    static LIVE: Cell<isize> = const { Cell::new(0) };
    static PEAK: Cell<isize> = const { Cell::new(0) };
    static LARGEST: Cell<usize> = const { Cell::new(0) };
}

fn count(delta: isize, size: usize) {
    let _ = LIVE.try_with(|l| {
        l.set(l.get() + delta);
        let _ = PEAK.try_with(|p| p.set(p.get().max(l.get())));
    });
    let _ = LARGEST.try_with(|m| m.set(m.get().max(size)));
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count(layout.size() as isize, layout.size());
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        count(-(layout.size() as isize), 0);
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new: usize) -> *mut u8 {
        count(new as isize - layout.size() as isize, new);
        unsafe { System.realloc(ptr, layout, new) }
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// `f()`, with the largest single allocation and the most bytes live at once during it.
fn measured<T>(f: impl FnOnce() -> T) -> (T, usize, usize) {
    let base = LIVE.with(Cell::get);
    PEAK.with(|p| p.set(base));
    LARGEST.with(|m| m.set(0));
    let out = f();
    let peak = PEAK.with(Cell::get) - base;
    (out, LARGEST.with(Cell::get), peak.max(0) as usize)
}

const MIB: usize = 1 << 20;

fn unhex(lines: &[&str]) -> Vec<u8> {
    let hex: String = lines.concat();
    (0..hex.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&hex[i..i + 2], 16).unwrap())
        .collect()
}

/// The error's message (the value itself is not printed where it loaded: it may be huge).
fn message<T>(r: smirk::Result<T>) -> String {
    match r {
        Ok(_) => panic!("loaded where an error was expected"),
        Err(e) => e.to_string(),
    }
}

/// Found by the fuzzer (torch target), minimised: a corrupt zip whose directory claims a
/// 1.9 GB `data.pkl`; the reader reserved what the directory claimed before reading a byte.
#[test]
fn checkpoint_claiming_a_huge_member_reserves_no_more_than_the_archive() {
    let bytes = unhex(&[
        "504b030414000000080000002100a3225da07f000000a700000010000000",
        "617263686976652f646174612e706b6c7d8eb10ac2301040af0d28dc97c4",
        "a588df202e19c4ba640bf572682034e572d1d5d5bf16eceefa783cdebb27",
        "2a3933692a73c5b344168ec7448abbd1fa0e005ea445e83184a629570cc2",
        "b796720cca732d129e07b4d66f01a06a91e9ceab8ea75c26bdae087fa1bd",
        "3700404b731bbd38b0ae0046ad33ae72cf9f0b1ddbf005504b0304140000",
        "00080000002100853de31908000000060000001100000061726368697665",
        "2f627974656f72646572cbc92c29c9490500504b03041400000008000000",
        "21001790e79117000000180000000e000000617263686976652f64617461",
        "2f3063600081067b0606060706060707068606070686050e00504b030414",
        "000000080000002100d19e675504000000020000000f0000006172636869",
        "76652f76657273696f6e33e60200504b0102140314000000080000002100",
        "a3225da07f000000a7000077100000000000000000000000a48100000000",
        "61d363686976652f646174612e706b6c504b010214031400000008000000",
        "2100853de3000000008000000000110000000000000000000000a481ad00",
        "0000617263686976652f627974656f72646572504b010214031400000000",
        "00000321001790e79117000000180000000e0000000000000000000000a4",
        "81e4000000617263686969652f646174612f30504b0102030000002100d1",
        "9e675504000000020000000f0000000000000000000000504b0506000000",
        "0004000400f6000000580100000000",
    ]);
    let (r, largest, _) = measured(|| read_checkpoint(&bytes));
    assert!(r.is_err());
    assert!(largest < MIB, "largest allocation {largest} bytes");
}

/// The same claim in an `.npz`: 64 MiB reserved for a member of a few bytes.
#[test]
fn npz_member_claiming_a_huge_size_reserves_no_more_than_the_archive() {
    let npy = write_npy(&NdArray::new(vec![2], ArrayData::I64(vec![1, 2])).unwrap()).unwrap();
    let mut z = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let stored =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    z.start_file("a.npy", stored).unwrap();
    z.write_all(&npy).unwrap();
    let mut bytes = z.finish().unwrap().into_inner();
    // The central directory's uncompressed size (offset 24 of its record): 2 GiB.
    let cd = bytes.windows(4).position(|w| w == b"PK\x01\x02").unwrap();
    bytes[cd + 24..cd + 28].copy_from_slice(&0x7fff_ffffu32.to_le_bytes());
    let (r, largest, _) = measured(|| read_npz(&bytes));
    let _ = r;
    assert!(largest < MIB, "largest allocation {largest} bytes");
}

/// Review, confirmed by `--replay`: a dict BUILT from itself doubles with every 2 bytes
/// (`2b`: DUP, BUILD); 68 bytes ran past 1 s and towards 16 GB.
#[test]
fn dict_built_from_itself_is_refused_as_a_pickle_bomb() {
    let bytes = [&b"}(K\x01K\x02u"[..], &b"2b".repeat(24), b"."].concat();
    let (r, _, peak) = measured(|| loads(&bytes));
    let m = message(r);
    assert!(m.contains("pickle bomb"), "{m}");
    assert!(peak < 128 * MIB, "{peak} bytes live");
}

/// Review, confirmed: `bytearray(b)` of one memoised 30 kB `bytes`, 5000 times (7 bytes of
/// opcodes each): 150 MB and 0.9 s from 65 kB, quadratic in the input.
#[test]
fn copies_of_a_memoised_bytes_are_refused_as_a_pickle_bomb() {
    let mut b = b"\x80\x02c__builtin__\nbytearray\nq\x00B".to_vec();
    b.extend(30_000u32.to_le_bytes());
    b.extend(vec![b'x'; 30_000]);
    b.extend(b"q\x010");
    b.extend(b"h\x00h\x01\x85R0".repeat(5000));
    b.extend(b"N.");
    let (r, _, peak) = measured(|| loads(&b));
    let m = message(r);
    assert!(m.contains("pickle bomb"), "{m}");
    assert!(peak < 64 * MIB, "{peak} bytes live");
}

/// Review, confirmed: a protocol 0 LONG of 60 000 digits took over 1 s (conversion is
/// quadratic in the digits); Python itself refuses more than 4300.
#[test]
fn long_of_too_many_digits_is_refused() {
    let bytes = [&b"L"[..], &b"9".repeat(60_000), b"L\n."].concat();
    let t = std::time::Instant::now();
    let m = message(loads(&bytes));
    assert!(m.contains("60000 digits"), "{m}");
    assert!(t.elapsed().as_millis() < 100, "{:?}", t.elapsed());
    // 4300 digits still load.
    let ok = [&b"L"[..], &b"9".repeat(4300), b"L\n."].concat();
    assert!(loads(&ok).is_ok());
}

/// Review, confirmed: one memoised `|S1` array under 1000 keys: each copy decodes to 60 000
/// strings (25 bytes each), 1.5 GB from 70 kB with 1000 keys more. Copies of shared data
/// are now held to twice the input and 4 MiB.
#[test]
fn shared_array_copied_under_many_keys_is_refused() {
    let n = 60_000u32;
    let mut p = b"\x80\x02}(U\x01acnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\nK\x00\x85U\x01b\x87R(K\x01(J".to_vec();
    p.extend(n.to_le_bytes());
    p.extend(b"tcnumpy\ndtype\nU\x02S1K\x00K\x01\x87R(K\x03U\x01|NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tb\x89T");
    p.extend(n.to_le_bytes());
    p.extend(vec![b'a'; n as usize]);
    p.extend(b"tbq\x00");
    for i in 0..1000 {
        let k = i.to_string();
        p.push(b'X');
        p.extend((k.len() as u32).to_le_bytes());
        p.extend(k.as_bytes());
        p.extend(b"h\x00");
    }
    p.extend(b"u.");
    let m = message(loads(&p));
    assert!(m.contains("copied out past"), "{m}");
}

/// A zip torch checkpoint of `data.pkl` (made with the fuzzer's layout) and one storage.
fn checkpoint(pkl: &[u8], storage: &[u8]) -> Vec<u8> {
    let mut z = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts = zip::write::SimpleFileOptions::default();
    for (name, b) in [
        ("archive/data.pkl", pkl),
        ("archive/byteorder", b"little"),
        ("archive/data/0", storage),
    ] {
        z.start_file(name, opts).unwrap();
        z.write_all(b).unwrap();
    }
    z.finish().unwrap().into_inner()
}

/// `{name: one-float storage viewed as `size` with zero strides}` for each name.
fn broadcast_state_dict(names: &[&str], size: [i32; 2]) -> Vec<u8> {
    let x = |s: &str| [&b"X"[..], &(s.len() as u32).to_le_bytes(), s.as_bytes()].concat();
    let j = |i: i32| [&b"J"[..], &i.to_le_bytes()].concat();
    let mut p = b"\x80\x02ccollections\nOrderedDict\n)R(".to_vec();
    for name in names {
        p.extend(x(name));
        p.extend(b"ctorch._utils\n_rebuild_tensor_v2\n((");
        p.extend(x("storage"));
        p.extend(b"ctorch\nFloatStorage\n");
        p.extend([x("0"), x("cpu"), j(1)].concat());
        p.extend(b"tQ");
        p.extend([j(0), b"(".to_vec(), j(size[0]), j(size[1])].concat());
        p.extend([b"t(".to_vec(), j(0), j(0)].concat());
        p.extend(b"t\x89ccollections\nOrderedDict\n)RtR");
    }
    p.extend(b"u.");
    p
}

/// Review, confirmed: stride-0 views of a one-element storage, each up to 2^26 elements: a
/// 956-byte checkpoint of three ran past 1 s and 1 GiB. Expansion is now held to 2^22
/// elements per file, over all its entries.
#[test]
fn broadcast_tensors_are_held_to_one_allowance_per_file() {
    let one = 1f32.to_le_bytes();
    let big = checkpoint(&broadcast_state_dict(&["a"], [4096, 4096]), &one);
    let m = message(read_checkpoint(&big));
    assert!(m.contains("expand"), "{m}");
    // Each within the allowance alone, not together.
    let two = checkpoint(&broadcast_state_dict(&["a", "b"], [2048, 2048]), &one);
    let m = message(read_checkpoint(&two));
    assert!(m.starts_with("b: ") && m.contains("expand"), "{m}");
    let fits = checkpoint(&broadcast_state_dict(&["a"], [2, 3]), &one);
    assert_eq!(
        read_checkpoint(&fits).unwrap()["a"].to_f32().unwrap(),
        vec![1.0; 6]
    );
}

/// Review, confirmed with the fuzz profile's overflow checks (a panic there; a wrapped size
/// and a misleading shape error in release): manifest sizes whose products overflow.
#[test]
fn bundle_manifest_sizes_that_overflow_are_named() {
    let b = bundle_with(|m| m.num_faces = 1 << 63);
    let m = message(Bundle::from_bytes(&b));
    assert!(m.contains("sizes overflow"), "{m}");
    let b = bundle_with(|m| (m.shape_total, m.exp_total) = (usize::MAX, 1));
    let m = message(Bundle::from_bytes(&b));
    assert!(m.contains("sizes overflow"), "{m}");
    assert!(Bundle::from_bytes(&bundle_with(|_| ())).is_ok());
}

/// A tiny valid bundle (4 vertices, 3 joints) with its manifest edited by `edit`.
fn bundle_with(edit: impl Fn(&mut smirk::model::bundle::Manifest)) -> Vec<u8> {
    use smirk::io::model_data::{FlameData, SmirkAssets};
    use smirk::model::bundle::Provenance;
    use smirk::model::flame::FlameConfig;
    let (v, j) = (4, 3);
    let flame = FlameData {
        num_vertices: v,
        num_joints: j,
        v_template: vec![0.0; v * 3],
        shapedirs: vec![0.0; v * 3 * 3],
        shape_total: 2,
        exp_total: 1,
        posedirs: vec![0.0; v * 3 * 9 * (j - 1)],
        j_regressor: vec![0.25; j * v],
        weights: vec![1.0 / 3.0; v * j],
        parents: vec![-1, 0, 0],
        faces: vec![[0, 1, 2], [1, 2, 3]],
    };
    let assets = SmirkAssets {
        l_eyelid: vec![0.0; v * 3],
        r_eyelid: vec![0.0; v * 3],
        ..SmirkAssets::default()
    };
    let p = Provenance::default();
    let config = FlameConfig {
        n_shape: 2,
        n_exp: 1,
    };
    let mut b = Bundle::new(
        flame,
        assets,
        None,
        Storage::F32,
        (p.clone(), p, None),
        config,
    )
    .unwrap();
    edit(&mut b.manifest);
    b.to_bytes().unwrap()
}
