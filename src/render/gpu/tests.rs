use super::*;

#[test]
fn rows_are_padded_to_the_copy_alignment() {
    assert_eq!(padded_bytes_per_row(224, 16), 3584);
    assert_eq!(padded_bytes_per_row(224, 4), 1024);
    assert_eq!(padded_bytes_per_row(64, 4), 256);
    assert_eq!(padded_bytes_per_row(65, 4), 512);
}

#[test]
fn params_match_the_shader_block() {
    // 5 vec4 lights then four f32: the WGSL uniform layout, no padding.
    assert_eq!(
        Params::new().bytes().len(),
        LIGHT_DIRECTIONS.len() * 16 + 16
    );
    assert!(shader_source().starts_with("const NUM_LIGHTS: u32 = 5u;"));
}
