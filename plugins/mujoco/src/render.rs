//! Offscreen RGB rendering through EGL (Mesa's software renderer on machines
//! without a GPU). An `MjRenderer` holds a GL context and is not `Send`, so each
//! thread keeps its own, one per model and image size.

use std::cell::RefCell;

use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;

use crate::scene::Camera;

type Data = MjData<std::sync::Arc<MjModel>>;

struct Slot {
    model: usize,
    height: u32,
    width: u32,
    renderer: MjRenderer,
}

thread_local! {
    static RENDERERS: RefCell<Vec<Slot>> = const { RefCell::new(Vec::new()) };
}

/// Renders `camera` without the geoms of `hidden_groups`; returns row-major RGB, top row first.
pub fn render(data: &mut Data, camera: &Camera, hidden_groups: &[usize]) -> Result<Vec<u8>, String> {
    let (height, width) = (camera.height, camera.width);
    let model_key = data.model().ffi() as *const _ as usize;
    RENDERERS.with(|slots| {
        let mut slots = slots.borrow_mut();
        let index = match slots.iter().position(|s| s.model == model_key && s.height == height && s.width == width) {
            Some(i) => i,
            None => {
                let renderer = MjRenderer::builder()
                    .width(width)
                    .height(height)
                    .build(data.model())
                    .map_err(|e| format!("cannot start the offscreen renderer ({width}x{height}, EGL): {e}"))?;
                let mut renderer = renderer;
                for &group in hidden_groups {
                    renderer.opts_mut().geomgroup[group] = 0;
                }
                slots.push(Slot { model: model_key, height, width, renderer });
                slots.len() - 1
            }
        };
        let renderer = &mut slots[index].renderer;
        renderer.set_camera(MjvCamera::new_fixed(camera.id));
        renderer.sync_data(data).map_err(|e| format!("renderer: {e}"))?;
        renderer.render().map_err(|e| format!("renderer: {e}"))?;
        renderer.rgb_flat().map(<[u8]>::to_vec).ok_or_else(|| "renderer produced no RGB image".to_string())
    })
}
