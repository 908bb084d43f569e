//! A headless OpenGL context through OSMesa (Mesa's off-screen renderer: llvmpipe on the CPU, no
//! display, no GPU), the same kind of context MuJoCo's Python bindings make for MUJOCO_GL=osmesa.

use std::ffi::c_void;
use std::marker::PhantomData;

use super::RenderError;

type OsMesaContext = *mut c_void;
const OSMESA_RGBA: u32 = 0x1908; // GL_RGBA
const GL_UNSIGNED_BYTE: u32 = 0x1401;
/// As `mujoco.osmesa.GLContext`: 24 depth bits, 8 stencil bits, no accumulation buffer.
const DEPTH_BITS: i32 = 24;
const STENCIL_BITS: i32 = 8;

#[link(name = "OSMesa")]
unsafe extern "C" {
    fn OSMesaCreateContextExt(
        format: u32,
        depth_bits: i32,
        stencil_bits: i32,
        accum_bits: i32,
        sharelist: OsMesaContext,
    ) -> OsMesaContext;
    fn OSMesaMakeCurrent(
        ctx: OsMesaContext,
        buffer: *mut c_void,
        kind: u32,
        width: i32,
        height: i32,
    ) -> u8;
    fn OSMesaDestroyContext(ctx: OsMesaContext);
}

/// An OSMesa context, current on the thread that made it for as long as it lives. Not `Send`:
/// a GL context belongs to one thread.
pub struct GlContext {
    ctx: OsMesaContext,
    /// The default framebuffer OSMesa draws into (MuJoCo renders to its own offscreen buffer, so
    /// this one only needs to exist).
    _buffer: Vec<u8>,
    _not_send: PhantomData<*mut ()>,
}

impl GlContext {
    pub fn new(width: u32, height: u32) -> Result<Self, RenderError> {
        // SAFETY: plain constructor; a null result is handled.
        let ctx = unsafe {
            OSMesaCreateContextExt(
                OSMESA_RGBA,
                DEPTH_BITS,
                STENCIL_BITS,
                0,
                std::ptr::null_mut(),
            )
        };
        if ctx.is_null() {
            return Err(RenderError::Gl("OSMesaCreateContextExt failed".into()));
        }
        let mut buffer = vec![0u8; width as usize * height as usize * 4];
        // SAFETY: the buffer holds width*height RGBA bytes and lives as long as the context.
        let ok = unsafe {
            OSMesaMakeCurrent(
                ctx,
                buffer.as_mut_ptr().cast(),
                GL_UNSIGNED_BYTE,
                width as i32,
                height as i32,
            )
        };
        if ok == 0 {
            // SAFETY: ctx came from OSMesaCreateContextExt and is not current anywhere.
            unsafe { OSMesaDestroyContext(ctx) };
            return Err(RenderError::Gl("OSMesaMakeCurrent failed".into()));
        }
        Ok(GlContext {
            ctx,
            _buffer: buffer,
            _not_send: PhantomData,
        })
    }
}

impl Drop for GlContext {
    fn drop(&mut self) {
        // SAFETY: ctx is valid; the MuJoCo render context that used it is dropped first (see
        // the field order of `Renderer`).
        unsafe { OSMesaDestroyContext(self.ctx) };
    }
}
