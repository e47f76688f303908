//! f32 matmuls. The encoders' large ones (every ViT-family layer) run on OpenBLAS where
//! the machine has it, else on the gemm crate.
//!
//! Why two: on an AMD EPYC (Zen 3, AVX2) Debian's OpenBLAS 0.3.21 ran ViT-B/16's
//! layer shapes at 86–94 GFLOP/s on one core and 178–189 on two, the gemm crate
//! at 78–86 and 114–169; on an Intel AVX-512 VM the two were level
//! (docs/BENCHMARKS.md). OpenBLAS is loaded at run time (`libopenblas.so.0`,
//! Debian's `libopenblas0-pthread`), so building pvrkit needs no BLAS and a
//! machine without one runs the gemm crate.
//!
//! The policies' learners call `gemm_crate` directly (their shards and seeds
//! run one core each, with their own transposes).
//!
//! `PVRKIT_SGEMM` picks: `auto` (the default: OpenBLAS if it loads), `openblas`
//! (warns once if it does not load) or `gemm`. Features differ between the two
//! by rounding only (parity with PyTorch holds on both; unit test below).

use std::ffi::{c_char, c_int, c_void, CStr};
use std::sync::OnceLock;

use rayon::prelude::*;

use gemm::Parallelism;

/// The environment variable that picks the backend.
pub const BACKEND_VAR: &str = "PVRKIT_SGEMM";
const LIBRARY: &CStr = c"libopenblas.so.0";

/// Which implementation runs `matmul`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    OpenBlas,
    GemmCrate,
}

impl Backend {
    /// The backend this process uses (read once from `PVRKIT_SGEMM`).
    pub fn current() -> Backend {
        *CURRENT.get_or_init(|| {
            let asked = std::env::var(BACKEND_VAR).unwrap_or_default();
            let (want_openblas, strict) = match asked.trim() {
                "" | "auto" => (true, false),
                "openblas" => (true, true),
                "gemm" => (false, false),
                other => {
                    eprintln!(
                        "warning: {BACKEND_VAR}={other:?} is not one of auto, openblas, gemm; using auto"
                    );
                    (true, false)
                }
            };
            if !want_openblas {
                return Backend::GemmCrate;
            }
            match OpenBlas::get() {
                Ok(_) => Backend::OpenBlas,
                Err(why) => {
                    if strict {
                        eprintln!("warning: {BACKEND_VAR}=openblas, but {why}; using the gemm crate");
                    }
                    Backend::GemmCrate
                }
            }
        })
    }

    /// For records of where a timing came from: `"OpenBLAS 0.3.21 …"` or `"gemm crate"`.
    pub fn describe(self) -> String {
        match (self, OpenBlas::get()) {
            (Backend::OpenBlas, Ok(blas)) => blas.config.clone(),
            _ => "gemm crate".to_string(),
        }
    }
}

static CURRENT: OnceLock<Backend> = OnceLock::new();

/// `c[m, n] = (c if accumulate, else 0) + a[m, k] · b[k, n]`, all row-major and
/// contiguous, on all of rayon's threads, on `backend` (`Backend::current()`
/// but in tests).
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul(
    backend: Backend,
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    c: &mut [f32],
    accumulate: bool,
) {
    assert!(
        a.len() == m * k && b.len() == k * n && c.len() == m * n,
        "matmul shapes"
    );
    if m == 0 || n == 0 {
        return;
    }
    let threads = rayon::current_num_threads();
    // Checked before any call: a fallback after some chunks ran would add them twice.
    let fits = [m, n, k].into_iter().all(|d| c_int::try_from(d).is_ok());
    if backend == Backend::OpenBlas && fits {
        if let Ok(blas) = OpenBlas::get() {
            // Rows split over rayon's threads, each a single-threaded call: OpenBLAS's
            // own thread pool spins between calls and took the cores from the
            // attention and LayerNorms that run on rayon's in between.
            let rows = m.div_ceil(threads).max(1);
            c.par_chunks_mut(rows * n)
                .zip(a.par_chunks(rows * k))
                .for_each(|(c, a)| blas.run(n, k, a, b, c, accumulate));
            return;
        }
    }
    let parallelism = match threads {
        1 => Parallelism::None,
        t => Parallelism::Rayon(t),
    };
    gemm_crate(m, n, k, c, accumulate, a, false, b, false, parallelism);
}

/// `dst[m×n] (+)= op(a)[m×k] · op(b)[k×n]` on the gemm crate, every buffer row-major; `a_t`
/// means `a` is stored `k×m` (use its transpose), `b_t` that `b` is `n×k`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm_crate(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    accumulate: bool,
    a: &[f32],
    a_t: bool,
    b: &[f32],
    b_t: bool,
    parallelism: Parallelism,
) {
    assert!(
        dst.len() >= m * n && a.len() >= m * k && b.len() >= k * n,
        "matmul buffer sizes"
    );
    let (a_rs, a_cs) = if a_t {
        (1, m as isize)
    } else {
        (k as isize, 1)
    };
    let (b_rs, b_cs) = if b_t {
        (1, k as isize)
    } else {
        (n as isize, 1)
    };
    // SAFETY: the strides describe row-major buffers whose lengths were checked above.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.as_ptr(),
            a_cs,
            a_rs,
            b.as_ptr(),
            b_cs,
            b_rs,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

type CblasSgemm = unsafe extern "C" fn(
    c_int, // layout
    c_int, // transa
    c_int, // transb
    c_int, // m
    c_int, // n
    c_int, // k
    f32,   // alpha
    *const f32,
    c_int, // lda
    *const f32,
    c_int, // ldb
    f32,   // beta
    *mut f32,
    c_int, // ldc
);
const CBLAS_ROW_MAJOR: c_int = 101;
const CBLAS_NO_TRANS: c_int = 111;

/// The loaded library: its `cblas_sgemm` and build string.
struct OpenBlas {
    sgemm: CblasSgemm,
    config: String,
}

static OPENBLAS: OnceLock<Result<OpenBlas, String>> = OnceLock::new();

impl OpenBlas {
    fn get() -> Result<&'static OpenBlas, &'static str> {
        OPENBLAS
            .get_or_init(OpenBlas::load)
            .as_ref()
            .map_err(String::as_str)
    }

    fn load() -> Result<OpenBlas, String> {
        // SAFETY: dlopen/dlsym with NUL-terminated names; the symbols are cast to
        // the signatures OpenBLAS's cblas.h declares for them.
        unsafe {
            let handle = libc::dlopen(LIBRARY.as_ptr(), libc::RTLD_NOW | libc::RTLD_LOCAL);
            if handle.is_null() {
                return Err(format!(
                    "{} could not be loaded: {}",
                    LIBRARY.to_string_lossy(),
                    dl_error()
                ));
            }
            let symbol = |name: &CStr| -> Result<*mut c_void, String> {
                let found = libc::dlsym(handle, name.as_ptr());
                if found.is_null() {
                    Err(format!(
                        "{} has no {}",
                        LIBRARY.to_string_lossy(),
                        name.to_string_lossy()
                    ))
                } else {
                    Ok(found)
                }
            };
            let sgemm = std::mem::transmute::<*mut c_void, CblasSgemm>(symbol(c"cblas_sgemm")?);
            let set_num_threads = std::mem::transmute::<*mut c_void, unsafe extern "C" fn(c_int)>(
                symbol(c"openblas_set_num_threads")?,
            );
            let config = match symbol(c"openblas_get_config") {
                Ok(get) => {
                    let get = std::mem::transmute::<
                        *mut c_void,
                        unsafe extern "C" fn() -> *const c_char,
                    >(get);
                    let config = CStr::from_ptr(get()).to_string_lossy().trim().to_string();
                    match config.starts_with("OpenBLAS") {
                        true => config,
                        false => format!("OpenBLAS {config}"),
                    }
                }
                Err(_) => "OpenBLAS".to_string(),
            };
            // Every call runs on its caller's thread (see `matmul`).
            set_num_threads(1);
            Ok(OpenBlas { sgemm, config })
        }
    }

    /// `c = (c if accumulate) + a · b` on the calling thread, for the `c.len() / n`
    /// rows of `a` and `c`; the caller checked that every dimension fits a C int.
    fn run(&self, n: usize, k: usize, a: &[f32], b: &[f32], c: &mut [f32], accumulate: bool) {
        let (m, n, k) = ((c.len() / n) as c_int, n as c_int, k as c_int);
        // SAFETY: the buffers hold the row-major [m, k], [k, n] and [m, n] the caller
        // checked; the leading dimensions are their row lengths (OpenBLAS wants them
        // ≥ 1 even where k = 0). A threaded OpenBLAS build takes calls from several
        // threads at once.
        unsafe {
            (self.sgemm)(
                CBLAS_ROW_MAJOR,
                CBLAS_NO_TRANS,
                CBLAS_NO_TRANS,
                m,
                n,
                k,
                1.0,
                a.as_ptr(),
                k.max(1),
                b.as_ptr(),
                n,
                if accumulate { 1.0 } else { 0.0 },
                c.as_mut_ptr(),
                n,
            );
        }
    }
}

fn dl_error() -> String {
    // SAFETY: dlerror returns NULL or a NUL-terminated message.
    unsafe {
        let message = libc::dlerror();
        if message.is_null() {
            "unknown error".to_string()
        } else {
            CStr::from_ptr(message).to_string_lossy().into_owned()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::seeded;

    #[test]
    fn both_backends_give_the_product_and_accumulate_onto_c() {
        // Odd sizes (edge tiles on both sides), one of them past a kernel's blocking.
        for (m, n, k) in [(1, 1, 1), (7, 13, 5), (197, 77, 300), (300, 1, 64)] {
            let (a, b, base) = (seeded(m * k, 1), seeded(k * n, 2), seeded(m * n, 3));
            let exact = |accumulate: bool| -> Vec<f64> {
                (0..m * n)
                    .map(|ij| {
                        let (i, j) = (ij / n, ij % n);
                        let dot: f64 = (0..k)
                            .map(|p| f64::from(a[i * k + p]) * f64::from(b[p * n + j]))
                            .sum();
                        dot + if accumulate { f64::from(base[ij]) } else { 0.0 }
                    })
                    .collect()
            };
            let mut backends = vec![Backend::GemmCrate];
            if OpenBlas::get().is_ok() {
                backends.push(Backend::OpenBlas);
            }
            for backend in backends {
                for accumulate in [false, true] {
                    let mut c = if accumulate {
                        base.clone()
                    } else {
                        vec![f32::NAN; m * n]
                    };
                    matmul(backend, m, n, k, &a, &b, &mut c, accumulate);
                    for (ij, (got, want)) in c.iter().zip(exact(accumulate)).enumerate() {
                        assert!(
                            (f64::from(*got) - want).abs() <= 1e-4 * want.abs().max(1.0),
                            "{backend:?} {m}x{n}x{k} accumulate {accumulate}, [{ij}]: {got} vs {want}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn the_library_is_found_where_the_set_up_installs_it() {
        // scripts/setup.sh installs Debian's libopenblas0-pthread; where it could not,
        // this says why instead of passing silently on the other backend.
        if std::path::Path::new("/usr/lib/x86_64-linux-gnu/libopenblas.so.0").exists() {
            let blas = OpenBlas::get().expect("libopenblas.so.0 is installed but did not load");
            assert!(blas.config.starts_with("OpenBLAS "), "{}", blas.config);
        }
    }
}
