//! Wavefront OBJ export of a mesh (1-based indices, metres).

use std::fmt::Write;

/// `vertices`: V x 3 flat; `faces`: triangles.
pub fn to_obj(vertices: &[f32], faces: &[[u32; 3]]) -> String {
    let mut s = String::with_capacity(vertices.len() * 12 + faces.len() * 20);
    s.push_str("# smirk-rs mesh\n");
    for v in vertices.chunks_exact(3) {
        let _ = writeln!(s, "v {} {} {}", v[0], v[1], v[2]);
    }
    for f in faces {
        let _ = writeln!(s, "f {} {} {}", f[0] + 1, f[1] + 1, f[2] + 1);
    }
    s
}

#[cfg(test)]
mod tests {
    #[test]
    fn one_triangle() {
        let s = super::to_obj(&[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.5], &[[0, 1, 2]]);
        assert_eq!(s, "# smirk-rs mesh\nv 0 0 0\nv 1 0 0\nv 0 1 0.5\nf 1 2 3\n");
    }
}
