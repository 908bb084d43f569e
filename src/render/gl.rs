//! Headless OpenGL contexts: OSMesa (Mesa's off-screen renderer, llvmpipe on the CPU: no
//! display, no GPU; the default) or EGL (a GPU's driver, or Mesa's software EGL device).
//!
//! The backend is chosen once per process, like MuJoCo's `MUJOCO_GL`: `PAIRLAB_GL=osmesa|egl`
//! (or `MUJOCO_GL`, if `PAIRLAB_GL` is unset). Both libraries are loaded at run time with
//! RTLD_GLOBAL, and only the chosen one: MuJoCo finds its GL functions through whichever of
//! `OSMesaGetProcAddress` / `eglGetProcAddress` the process has, so the two must not both be
//! loaded. It also means a machine without one of them can still use the other.

use std::ffi::c_void;
use std::marker::PhantomData;
use std::sync::OnceLock;

use libloading::os::unix::{Library, RTLD_GLOBAL, RTLD_NOW, Symbol};

use super::RenderError;

/// Which GL implementation renders.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GlBackend {
    OsMesa,
    Egl,
}

impl GlBackend {
    /// `PAIRLAB_GL`, else `MUJOCO_GL`, else OSMesa.
    pub fn from_env() -> Result<Self, RenderError> {
        let var = std::env::var("PAIRLAB_GL")
            .ok()
            .map(|v| ("PAIRLAB_GL", v))
            .or_else(|| std::env::var("MUJOCO_GL").ok().map(|v| ("MUJOCO_GL", v)));
        match var {
            None => Ok(GlBackend::OsMesa),
            Some((_, v)) if v.eq_ignore_ascii_case("osmesa") => Ok(GlBackend::OsMesa),
            Some((_, v)) if v.eq_ignore_ascii_case("egl") => Ok(GlBackend::Egl),
            Some((name, v)) => Err(RenderError::Gl(format!(
                "{name}={v:?} is not a backend pairlab has: use osmesa (CPU, default) or egl (GPU)"
            ))),
        }
    }

    fn name(self) -> &'static str {
        match self {
            GlBackend::OsMesa => "osmesa",
            GlBackend::Egl => "egl",
        }
    }
}

/// The process's GL library, loaded once.
enum Loaded {
    OsMesa(OsMesaFns),
    Egl(EglFns),
}

static LOADED: OnceLock<Result<(GlBackend, Loaded), String>> = OnceLock::new();

fn open(names: &[&str]) -> Result<Library, String> {
    let mut errors = Vec::new();
    for name in names {
        // SAFETY: loading a system GL library runs its initialisers, as linking it would.
        match unsafe { Library::open(Some(*name), RTLD_NOW | RTLD_GLOBAL) } {
            Ok(lib) => return Ok(lib),
            Err(e) => errors.push(e.to_string()),
        }
    }
    Err(errors.join("; "))
}

/// Looks a function up and keeps it for the life of the process (the library is never closed).
unsafe fn sym<T: Copy>(lib: &'static Library, name: &[u8]) -> Result<T, String> {
    // SAFETY: the caller names the C signature `T` of `name`.
    let s: Symbol<T> = unsafe { lib.get(name) }.map_err(|e| e.to_string())?;
    Ok(*s)
}

fn loaded(backend: GlBackend) -> Result<&'static Loaded, RenderError> {
    let got = LOADED.get_or_init(|| {
        let l = match backend {
            GlBackend::OsMesa => OsMesaFns::load().map(Loaded::OsMesa),
            GlBackend::Egl => EglFns::load().map(Loaded::Egl),
        };
        l.map(|l| (backend, l))
    });
    match got {
        Ok((b, l)) if *b == backend => Ok(l),
        Ok((b, _)) => Err(RenderError::Gl(format!(
            "this process already renders with {}; it cannot switch to {}",
            b.name(),
            backend.name()
        ))),
        Err(e) => Err(RenderError::Gl(format!(
            "cannot load the {} library ({e}); `make setup` installs OSMesa (libosmesa6-dev); \
             EGL needs a GPU driver or Mesa's libegl-mesa0",
            backend.name()
        ))),
    }
}

// --- OSMesa ------------------------------------------------------------------------------------

type OsMesaContext = *mut c_void;
const OSMESA_RGBA: u32 = 0x1908; // GL_RGBA
const GL_UNSIGNED_BYTE: u32 = 0x1401;

struct OsMesaFns {
    create: unsafe extern "C" fn(u32, i32, i32, i32, OsMesaContext) -> OsMesaContext,
    make_current: unsafe extern "C" fn(OsMesaContext, *mut c_void, u32, i32, i32) -> u8,
    destroy: unsafe extern "C" fn(OsMesaContext),
}

impl OsMesaFns {
    fn load() -> Result<Self, String> {
        let lib: &'static Library = Box::leak(Box::new(open(&[
            "libOSMesa.so.8",
            "libOSMesa.so.6",
            "libOSMesa.so",
        ])?));
        // SAFETY: the signatures are those of GL/osmesa.h.
        unsafe {
            Ok(OsMesaFns {
                create: sym(lib, b"OSMesaCreateContextExt\0")?,
                make_current: sym(lib, b"OSMesaMakeCurrent\0")?,
                destroy: sym(lib, b"OSMesaDestroyContext\0")?,
            })
        }
    }
}

// --- EGL ---------------------------------------------------------------------------------------

type EglDisplay = *mut c_void;
type EglConfig = *mut c_void;
type EglContext = *mut c_void;
type EglDevice = *mut c_void;
const EGL_NONE: i32 = 0x3038;
const EGL_RED_SIZE: i32 = 0x3024;
const EGL_GREEN_SIZE: i32 = 0x3023;
const EGL_BLUE_SIZE: i32 = 0x3022;
const EGL_ALPHA_SIZE: i32 = 0x3021;
const EGL_DEPTH_SIZE: i32 = 0x3025;
const EGL_STENCIL_SIZE: i32 = 0x3026;
const EGL_COLOR_BUFFER_TYPE: i32 = 0x303F;
const EGL_RGB_BUFFER: i32 = 0x308E;
const EGL_SURFACE_TYPE: i32 = 0x3033;
const EGL_PBUFFER_BIT: i32 = 0x0001;
const EGL_RENDERABLE_TYPE: i32 = 0x3040;
const EGL_OPENGL_BIT: i32 = 0x0008;
const EGL_OPENGL_API: u32 = 0x30A2;
const EGL_PLATFORM_DEVICE_EXT: u32 = 0x313F;

struct EglFns {
    get_proc: unsafe extern "C" fn(*const std::ffi::c_char) -> *mut c_void,
    initialize: unsafe extern "C" fn(EglDisplay, *mut i32, *mut i32) -> u32,
    choose_config:
        unsafe extern "C" fn(EglDisplay, *const i32, *mut EglConfig, i32, *mut i32) -> u32,
    bind_api: unsafe extern "C" fn(u32) -> u32,
    create_context:
        unsafe extern "C" fn(EglDisplay, EglConfig, EglContext, *const i32) -> EglContext,
    make_current: unsafe extern "C" fn(EglDisplay, *mut c_void, *mut c_void, EglContext) -> u32,
    destroy_context: unsafe extern "C" fn(EglDisplay, EglContext) -> u32,
    get_error: unsafe extern "C" fn() -> i32,
}

impl EglFns {
    fn load() -> Result<Self, String> {
        let lib: &'static Library = Box::leak(Box::new(open(&["libEGL.so.1", "libEGL.so"])?));
        // SAFETY: the signatures are those of EGL/egl.h.
        unsafe {
            Ok(EglFns {
                get_proc: sym(lib, b"eglGetProcAddress\0")?,
                initialize: sym(lib, b"eglInitialize\0")?,
                choose_config: sym(lib, b"eglChooseConfig\0")?,
                bind_api: sym(lib, b"eglBindAPI\0")?,
                create_context: sym(lib, b"eglCreateContext\0")?,
                make_current: sym(lib, b"eglMakeCurrent\0")?,
                destroy_context: sym(lib, b"eglDestroyContext\0")?,
                get_error: sym(lib, b"eglGetError\0")?,
            })
        }
    }

    /// A display on an EGL device, as MuJoCo's Python `egl` backend picks one:
    /// `PAIRLAB_EGL_DEVICE` (or `MUJOCO_EGL_DEVICE_ID`) selects, else the first that initialises.
    unsafe fn display(&self) -> Result<EglDisplay, RenderError> {
        type QueryDevices = unsafe extern "C" fn(i32, *mut EglDevice, *mut i32) -> u32;
        type PlatformDisplay = unsafe extern "C" fn(u32, *mut c_void, *const i32) -> EglDisplay;
        // SAFETY (whole body): EGL entry points called with the arguments egl.h documents.
        unsafe {
            let q = (self.get_proc)(c"eglQueryDevicesEXT".as_ptr());
            let p = (self.get_proc)(c"eglGetPlatformDisplayEXT".as_ptr());
            if q.is_null() || p.is_null() {
                return Err(RenderError::Gl(
                    "EGL has no EGL_EXT_device_enumeration / EGL_EXT_platform_device".into(),
                ));
            }
            let query: QueryDevices = std::mem::transmute(q);
            let platform: PlatformDisplay = std::mem::transmute(p);
            let mut devices = [std::ptr::null_mut(); 16];
            let mut n = 0;
            if query(16, devices.as_mut_ptr(), &mut n) == 0 || n == 0 {
                return Err(RenderError::Gl("EGL found no devices".into()));
            }
            let wanted = std::env::var("PAIRLAB_EGL_DEVICE")
                .or_else(|_| std::env::var("MUJOCO_EGL_DEVICE_ID"))
                .ok()
                .and_then(|s| s.parse::<usize>().ok());
            let candidates: Vec<usize> = match wanted {
                Some(i) if i < n as usize => vec![i],
                Some(i) => {
                    return Err(RenderError::Gl(format!(
                        "EGL device {i} asked for, {n} found"
                    )));
                }
                None => (0..n as usize).collect(),
            };
            for i in candidates {
                let d = platform(EGL_PLATFORM_DEVICE_EXT, devices[i], std::ptr::null());
                let (mut major, mut minor) = (0, 0);
                if !d.is_null() && (self.initialize)(d, &mut major, &mut minor) != 0 {
                    return Ok(d);
                }
            }
            Err(RenderError::Gl(format!(
                "no EGL device initialised (eglGetError 0x{:x})",
                (self.get_error)()
            )))
        }
    }
}

// --- the context -------------------------------------------------------------------------------

enum Handle {
    OsMesa {
        fns: &'static OsMesaFns,
        ctx: OsMesaContext,
        _buffer: Vec<u8>,
    },
    Egl {
        fns: &'static EglFns,
        display: EglDisplay,
        ctx: EglContext,
    },
}

/// A GL context, current on the thread that made it for as long as it lives. Not `Send`: a GL
/// context belongs to one thread.
pub struct GlContext {
    handle: Handle,
    _not_send: PhantomData<*mut ()>,
}

impl GlContext {
    pub fn new(backend: GlBackend, width: u32, height: u32) -> Result<Self, RenderError> {
        let handle = match loaded(backend)? {
            Loaded::OsMesa(fns) => {
                // As `mujoco.osmesa.GLContext`: RGBA, 24 depth bits, 8 stencil, no accumulation.
                // SAFETY: plain constructor; a null result is handled.
                let ctx = unsafe { (fns.create)(OSMESA_RGBA, 24, 8, 0, std::ptr::null_mut()) };
                if ctx.is_null() {
                    return Err(RenderError::Gl("OSMesaCreateContextExt failed".into()));
                }
                // The default framebuffer OSMesa draws into; MuJoCo renders to its own
                // offscreen buffer, so this one only needs to exist.
                let mut buffer = vec![0u8; width as usize * height as usize * 4];
                // SAFETY: the buffer holds width*height RGBA bytes and lives with the context.
                let ok = unsafe {
                    (fns.make_current)(
                        ctx,
                        buffer.as_mut_ptr().cast(),
                        GL_UNSIGNED_BYTE,
                        width as i32,
                        height as i32,
                    )
                };
                if ok == 0 {
                    // SAFETY: ctx is valid and not current anywhere.
                    unsafe { (fns.destroy)(ctx) };
                    return Err(RenderError::Gl("OSMesaMakeCurrent failed".into()));
                }
                Handle::OsMesa {
                    fns,
                    ctx,
                    _buffer: buffer,
                }
            }
            Loaded::Egl(fns) => {
                // SAFETY (block): EGL calls with the arguments egl.h documents; every failure
                // is checked and reported.
                unsafe {
                    let display = fns.display()?;
                    let attribs = [
                        EGL_RED_SIZE,
                        8,
                        EGL_GREEN_SIZE,
                        8,
                        EGL_BLUE_SIZE,
                        8,
                        EGL_ALPHA_SIZE,
                        8,
                        EGL_DEPTH_SIZE,
                        24,
                        EGL_STENCIL_SIZE,
                        8,
                        EGL_COLOR_BUFFER_TYPE,
                        EGL_RGB_BUFFER,
                        EGL_SURFACE_TYPE,
                        EGL_PBUFFER_BIT,
                        EGL_RENDERABLE_TYPE,
                        EGL_OPENGL_BIT,
                        EGL_NONE,
                    ];
                    let mut config = std::ptr::null_mut();
                    let mut n = 0;
                    if (fns.choose_config)(display, attribs.as_ptr(), &mut config, 1, &mut n) == 0
                        || n < 1
                    {
                        return Err(RenderError::Gl("eglChooseConfig found no config".into()));
                    }
                    if (fns.bind_api)(EGL_OPENGL_API) == 0 {
                        return Err(RenderError::Gl("eglBindAPI(EGL_OPENGL_API) failed".into()));
                    }
                    let ctx = (fns.create_context)(
                        display,
                        config,
                        std::ptr::null_mut(),
                        std::ptr::null(),
                    );
                    if ctx.is_null() {
                        return Err(RenderError::Gl(format!(
                            "eglCreateContext failed (0x{:x})",
                            (fns.get_error)()
                        )));
                    }
                    // Surfaceless: MuJoCo renders into its own framebuffer objects.
                    if (fns.make_current)(display, std::ptr::null_mut(), std::ptr::null_mut(), ctx)
                        == 0
                    {
                        (fns.destroy_context)(display, ctx);
                        return Err(RenderError::Gl(format!(
                            "eglMakeCurrent failed (0x{:x})",
                            (fns.get_error)()
                        )));
                    }
                    Handle::Egl { fns, display, ctx }
                }
            }
        };
        Ok(GlContext {
            handle,
            _not_send: PhantomData,
        })
    }
}

impl Drop for GlContext {
    fn drop(&mut self) {
        // SAFETY: the handles are valid; the MuJoCo render context that used this context is
        // dropped first (see the field order of `Renderer`).
        unsafe {
            match &self.handle {
                Handle::OsMesa { fns, ctx, .. } => (fns.destroy)(*ctx),
                Handle::Egl { fns, display, ctx } => {
                    (fns.make_current)(
                        *display,
                        std::ptr::null_mut(),
                        std::ptr::null_mut(),
                        std::ptr::null_mut(),
                    );
                    (fns.destroy_context)(*display, *ctx);
                }
            }
        }
    }
}
