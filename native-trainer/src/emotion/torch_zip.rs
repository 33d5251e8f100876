//! A minimal writer of `torch.save`'s zip format (stored entries, pickle protocol 2), enough
//! for a `{"state_dict": OrderedDict(name → tensor), "epoch": 1}` checkpoint.

pub enum Values {
    F32(Vec<f32>),
    I64(Vec<i64>),
}

pub struct Entry {
    pub name: String,
    pub shape: Vec<usize>,
    pub values: Values,
}

impl Entry {
    pub fn float(name: String, shape: Vec<usize>, v: Vec<f32>) -> Self {
        Entry {
            name,
            shape,
            values: Values::F32(v),
        }
    }
    pub fn long(name: String, shape: Vec<usize>, v: Vec<i64>) -> Self {
        Entry {
            name,
            shape,
            values: Values::I64(v),
        }
    }
}

fn unicode(p: &mut Vec<u8>, s: &str) {
    p.push(b'X');
    p.extend((s.len() as u32).to_le_bytes());
    p.extend(s.as_bytes());
}

fn int(p: &mut Vec<u8>, v: usize) {
    p.push(b'J');
    p.extend((v as i32).to_le_bytes());
}

fn global(p: &mut Vec<u8>, module: &str, name: &str) {
    p.push(b'c');
    p.extend(format!("{module}\n{name}\n").as_bytes());
}

fn int_tuple(p: &mut Vec<u8>, v: &[usize]) {
    p.push(b'(');
    for x in v {
        int(p, *x);
    }
    p.push(b't');
}

fn tensor(p: &mut Vec<u8>, key: usize, e: &Entry) {
    let (class, numel) = match &e.values {
        Values::F32(v) => ("FloatStorage", v.len()),
        Values::I64(v) => ("LongStorage", v.len()),
    };
    global(p, "torch._utils", "_rebuild_tensor_v2");
    p.push(b'(');
    // Persistent id ('storage', class, key, 'cpu', numel).
    p.push(b'(');
    unicode(p, "storage");
    global(p, "torch", class);
    unicode(p, &key.to_string());
    unicode(p, "cpu");
    int(p, numel);
    p.push(b't');
    p.push(b'Q');
    int(p, 0);
    int_tuple(p, &e.shape);
    let mut stride = vec![1usize; e.shape.len()];
    for i in (0..e.shape.len().saturating_sub(1)).rev() {
        stride[i] = stride[i + 1] * e.shape[i + 1];
    }
    int_tuple(p, &stride);
    p.push(0x89); // False: requires_grad
    global(p, "collections", "OrderedDict");
    p.extend(b")R");
    p.push(b't');
    p.push(b'R');
}

fn crc32(data: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in data {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                (c >> 1) ^ 0xEDB8_8320
            } else {
                c >> 1
            };
        }
    }
    !c
}

/// Stored (uncompressed) zip of `files`.
fn zip(files: &[(String, Vec<u8>)]) -> Vec<u8> {
    let (mut out, mut central) = (Vec::new(), Vec::new());
    let u16s = |v: &mut Vec<u8>, xs: &[u16]| xs.iter().for_each(|x| v.extend(x.to_le_bytes()));
    for (name, data) in files {
        let offset = out.len() as u32;
        let crc = crc32(data);
        let len = data.len() as u32;
        out.extend(0x0403_4b50u32.to_le_bytes());
        u16s(&mut out, &[20, 0, 0, 0, 0]);
        for v in [crc, len, len] {
            out.extend(v.to_le_bytes());
        }
        u16s(&mut out, &[name.len() as u16, 0]);
        out.extend(name.as_bytes());
        out.extend(data);
        central.extend(0x0201_4b50u32.to_le_bytes());
        u16s(&mut central, &[20, 20, 0, 0, 0, 0]);
        for v in [crc, len, len] {
            central.extend(v.to_le_bytes());
        }
        u16s(&mut central, &[name.len() as u16, 0, 0, 0, 0]);
        central.extend(0u32.to_le_bytes());
        central.extend(offset.to_le_bytes());
        central.extend(name.as_bytes());
    }
    let cd_offset = out.len() as u32;
    let cd_len = central.len() as u32;
    out.extend(central);
    out.extend(0x0605_4b50u32.to_le_bytes());
    let n = files.len() as u16;
    u16s(&mut out, &[0, 0, n, n]);
    out.extend(cd_len.to_le_bytes());
    out.extend(cd_offset.to_le_bytes());
    u16s(&mut out, &[0]);
    out
}

/// `torch.save({top: OrderedDict(entries), "epoch": 1})`.
pub fn checkpoint(top: &str, entries: &[Entry]) -> Vec<u8> {
    let mut p = vec![0x80, 2, b'}', b'('];
    unicode(&mut p, top);
    global(&mut p, "collections", "OrderedDict");
    p.extend(b")R");
    p.push(b'(');
    for (i, e) in entries.iter().enumerate() {
        unicode(&mut p, &e.name);
        tensor(&mut p, i, e);
    }
    p.push(b'u');
    unicode(&mut p, "epoch");
    int(&mut p, 1);
    p.extend(b"u.");
    let mut files = vec![
        ("archive/data.pkl".to_string(), p),
        ("archive/byteorder".to_string(), b"little".to_vec()),
        ("archive/version".to_string(), b"3\n".to_vec()),
    ];
    for (i, e) in entries.iter().enumerate() {
        let bytes: Vec<u8> = match &e.values {
            Values::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            Values::I64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        };
        files.push((format!("archive/data/{i}"), bytes));
    }
    zip(&files)
}
