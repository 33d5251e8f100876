//! Reading a drawn render back from the GPU (a mapped buffer awaited as a future).

use super::*;

/// A submitted draw whose targets are still to be read back to the host.
#[derive(Debug)]
#[must_use = "the render is only on the GPU until read"]
pub struct DrawnRender {
    pub(crate) device: wgpu::Device,
    pub(crate) size: usize,
    pub(crate) readback: wgpu::Buffer,
    pub(crate) shade_row: usize,
    pub(crate) face_row: usize,
    pub(crate) face_offset: usize,
}

impl DrawnRender {
    /// The draw as a host [`Render`] (image, mask, `pix_to_face`, barycentrics).
    pub async fn read(self) -> Result<Render> {
        let DrawnRender {
            device,
            size,
            readback,
            shade_row,
            face_row,
            face_offset,
        } = self;
        let n = size * size;
        let mapped = MapFuture::default();
        let done = mapped.state.clone();
        readback
            .slice(..)
            .map_async(wgpu::MapMode::Read, move |r| done.finish(r));
        // Natively this runs the copy and the callback; in a browser it does nothing and the
        // callback comes from the event loop.
        #[cfg(not(target_family = "wasm"))]
        device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| gpu_error("waiting for the device", e))?;
        #[cfg(target_family = "wasm")]
        let _ = &device;
        mapped
            .await
            .map_err(|e| gpu_error("reading the render back", e))?;

        let mut out = empty_render(size);
        {
            let bytes = readback
                .slice(..)
                .get_mapped_range()
                .map_err(|e| gpu_error("mapping the readback", e))?;
            let word = |at: usize| [bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]];
            for i in 0..size {
                for j in 0..size {
                    let k = i * size + j;
                    let s = i * shade_row + j * 16;
                    let px: [f32; 4] = std::array::from_fn(|c| f32::from_le_bytes(word(s + 4 * c)));
                    let f = i32::from_le_bytes(word(face_offset + i * face_row + j * 4));
                    if f < 0 {
                        continue;
                    }
                    out.pix_to_face[k] = f;
                    out.bary[k] = [px[0], px[1], px[2]];
                    for ch in 0..3 {
                        out.image[ch * n + k] = px[3];
                    }
                    out.mask[k] = if px[3] != 0.0 { 1.0 } else { 0.0 };
                }
            }
        }
        readback.unmap();
        Ok(out)
    }
}

/// Nothing drawn: background everywhere, as [`render::render`] gives for no triangles.
pub(crate) fn empty_render(size: usize) -> Render {
    let n = size * size;
    Render {
        size,
        image: vec![0.0; 3 * n],
        mask: vec![0.0; n],
        pix_to_face: vec![-1; n],
        bary: vec![[-1.0; 3]; n],
    }
}

pub(crate) type MapResult = std::result::Result<(), wgpu::BufferAsyncError>;

#[derive(Default)]
pub(crate) struct MapState {
    pub(crate) result: Mutex<(Option<MapResult>, Option<Waker>)>,
}

impl MapState {
    pub(crate) fn finish(&self, r: MapResult) {
        let mut s = self.result.lock().expect("map state");
        s.0 = Some(r);
        if let Some(w) = s.1.take() {
            w.wake();
        }
    }
}

/// The end of a `map_async`, as a future.
#[derive(Default)]
pub(crate) struct MapFuture {
    pub(crate) state: Arc<MapState>,
}

impl Future for MapFuture {
    type Output = MapResult;

    fn poll(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<MapResult> {
        let mut s = self.state.result.lock().expect("map state");
        match s.0.take() {
            Some(r) => Poll::Ready(r),
            None => {
                s.1 = Some(cx.waker().clone());
                Poll::Pending
            }
        }
    }
}
