//! oneDNN's matmul (bf16 and f32; Debian `libdnnl-dev`; feature `onednn`) for linears and
//! attention, for inference only: gradients keep candle's ops. `GRASPMOLMO_ONEDNN=0` turns it off
//! (to compare against candle in one binary).

use std::ffi::{c_char, CStr};
use std::sync::OnceLock;

use half::bf16;

use candle_core::{
    backend::BackendStorage, CpuStorage, CustomOp2, CustomOp3, DType, Layout, Shape, Tensor,
};

extern "C" {
    fn graspmolmo_onednn_linear(
        m: i64,
        k: i64,
        n: i64,
        f32: i32,
        x: *const std::ffi::c_void,
        w: *const std::ffi::c_void,
        bias: *const std::ffi::c_void,
        y: *mut std::ffi::c_void,
        err: *mut c_char,
        err_len: usize,
    ) -> i32;
    fn graspmolmo_onednn_matmul(
        batch: i64,
        m: i64,
        k: i64,
        n: i64,
        ab_f32: i32,
        a: *const std::ffi::c_void,
        a_strides: *const i64,
        b: *const std::ffi::c_void,
        b_strides: *const i64,
        c: *mut std::ffi::c_void,
        c_f32: i32,
        err: *mut c_char,
        err_len: usize,
    ) -> i32;
    fn graspmolmo_onednn_impl(m: i64, k: i64, n: i64, out: *mut c_char, out_len: usize) -> i32;
}

/// A new f32 (or bf16) buffer of `len` values that `write` fills through the pointer it is
/// given, without zeroing it first.
///
/// # Safety
/// When `write` returns `Ok`, it must have written all `len` values.
unsafe fn written_by(
    len: usize,
    f32: bool,
    mut write: impl FnMut(*mut std::ffi::c_void) -> candle_core::Result<()>,
) -> candle_core::Result<CpuStorage> {
    Ok(if f32 {
        let mut v: Vec<f32> = Vec::with_capacity(len);
        write(v.as_mut_ptr().cast())?;
        // SAFETY: the caller's contract: `write` filled all `len` values.
        unsafe { v.set_len(len) };
        CpuStorage::F32(v)
    } else {
        let mut v: Vec<bf16> = Vec::with_capacity(len);
        write(v.as_mut_ptr().cast())?;
        // SAFETY: as above.
        unsafe { v.set_len(len) };
        CpuStorage::BF16(v)
    })
}

/// `Ok` for a C call's 0, else its message (from `err`, written by the C side) after `what`.
fn status(rc: i32, err: &[c_char], what: impl Fn() -> String) -> candle_core::Result<()> {
    if rc == 0 {
        return Ok(());
    }
    let msg = match CStr::from_bytes_until_nul(bytemuck_chars(err)) {
        Ok(c) => c.to_string_lossy().into_owned(),
        Err(_) => "(no message)".into(),
    };
    Err(candle_core::Error::Msg(format!("{}: {msg}", what())))
}

/// A C char buffer as bytes.
fn bytemuck_chars(err: &[c_char]) -> &[u8] {
    // SAFETY: c_char and u8 have the same size and alignment; any bit pattern is a valid u8.
    unsafe { std::slice::from_raw_parts(err.as_ptr().cast(), err.len()) }
}

/// Whether linears and batched products take oneDNN here: an x86-64 CPU with AVX512-BF16 (AMX
/// CPUs have it), and `GRASPMOLMO_ONEDNN` not set to `0`.
pub fn enabled() -> bool {
    static ON: OnceLock<bool> = OnceLock::new();
    *ON.get_or_init(|| {
        let wanted = std::env::var("GRASPMOLMO_ONEDNN").map_or(true, |v| v != "0");
        let cpu = crate::dense::native_bf16_cpu();
        let on = wanted && cpu;
        tracing::debug!(on, wanted, cpu, "oneDNN products");
        on
    })
}

/// The oneDNN implementation chosen for an `m x k` by `k x n` bf16 product (e.g.
/// `brg:avx512_core_amx_bf16`).
pub fn implementation(m: usize, k: usize, n: usize) -> Result<String, String> {
    let mut buf = [0 as c_char; 256];
    // SAFETY: the buffer outlives the call and its length is passed with it.
    let rc = unsafe {
        graspmolmo_onednn_impl(m as i64, k as i64, n as i64, buf.as_mut_ptr(), buf.len())
    };
    // SAFETY: the C side always NUL-terminates within `buf` (snprintf).
    let s = unsafe { CStr::from_ptr(buf.as_ptr()) }
        .to_string_lossy()
        .into_owned();
    if rc == 0 {
        Ok(s)
    } else {
        Err(s)
    }
}

/// `x W^T (+ b)` through oneDNN when it applies (bf16 or f32 on the CPU, no gradient being
/// recorded), else `None` for candle's path.
pub(crate) fn linear(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
) -> candle_core::Result<Option<Tensor>> {
    let dtype = x.dtype();
    let applies = matches!(dtype, DType::BF16 | DType::F32)
        && w.dtype() == dtype
        && b.is_none_or(|b| b.dtype() == dtype)
        && x.device().is_cpu()
        && !crate::autograd::differentiable()
        && enabled();
    if !applies {
        return Ok(None);
    }
    let x = x.contiguous()?;
    let w = w.contiguous()?;
    Ok(Some(match b {
        Some(b) => x.apply_op3_no_bwd(&w, &b.contiguous()?, &Linear)?,
        None => x.apply_op2_no_bwd(&w, &Linear)?,
    }))
}

struct Linear;

/// The contiguous data of a bf16 or f32 CPU tensor.
#[derive(Clone, Copy)]
enum Data<'a> {
    Bf16(&'a [bf16]),
    F32(&'a [f32]),
}

impl Data<'_> {
    fn len(self) -> usize {
        match self {
            Data::Bf16(v) => v.len(),
            Data::F32(v) => v.len(),
        }
    }

    fn ptr(self) -> *const std::ffi::c_void {
        match self {
            Data::Bf16(v) => v.as_ptr().cast(),
            Data::F32(v) => v.as_ptr().cast(),
        }
    }

    fn is_f32(self) -> bool {
        matches!(self, Data::F32(_))
    }
}

fn data<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<Data<'a>> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::BF16(v), Some((start, end))) => Ok(Data::Bf16(&v[start..end])),
        (CpuStorage::F32(v), Some((start, end))) => Ok(Data::F32(&v[start..end])),
        _ => Err(candle_core::Error::Msg(format!(
            "oneDNN linear: {what} must be a contiguous bf16 or f32 tensor, got {:?}",
            s.dtype()
        ))),
    }
}

fn run(
    x: (&CpuStorage, &Layout),
    w: (&CpuStorage, &Layout),
    b: Option<(&CpuStorage, &Layout)>,
) -> candle_core::Result<(CpuStorage, Shape)> {
    let (xs, xl) = (data(x.0, x.1, "the input")?, x.1);
    let ws = data(w.0, w.1, "the weight")?;
    let (n, k) = w.1.shape().dims2()?;
    let x_dims = xl.shape().dims();
    if x_dims.last() != Some(&k) {
        return Err(candle_core::Error::ShapeMismatchBinaryOp {
            lhs: xl.shape().clone(),
            rhs: w.1.shape().clone(),
            op: "onednn-linear",
        });
    }
    let bs = b.map(|(s, l)| data(s, l, "the bias")).transpose()?;
    let f32 = xs.is_f32();
    if ws.is_f32() != f32 || bs.is_some_and(|b| b.is_f32() != f32) {
        return Err(candle_core::Error::Msg(
            "oneDNN linear: input, weight and bias must share one dtype".into(),
        ));
    }
    if bs.is_some_and(|b| b.len() != n) {
        return Err(candle_core::Error::Msg(format!(
            "oneDNN linear: bias of {} values for {n} outputs",
            bs.map_or(0, Data::len)
        )));
    }
    let m = xs.len() / k.max(1);
    let len = m * n;
    let mut err = [0 as c_char; 512];
    let call = |y: *mut std::ffi::c_void| -> candle_core::Result<()> {
        if len == 0 {
            return Ok(());
        }
        // SAFETY: the slices hold m*k, n*k and n values of one dtype (checked above), `y` has
        // room for m*n of them, and the C side writes only `y` and `err` (within its length).
        let rc = unsafe {
            graspmolmo_onednn_linear(
                m as i64,
                k as i64,
                n as i64,
                i32::from(f32),
                xs.ptr(),
                ws.ptr(),
                bs.map_or(std::ptr::null(), Data::ptr),
                y,
                err.as_mut_ptr(),
                err.len(),
            )
        };
        status(rc, &err, || {
            format!("oneDNN linear [{m} x {k}] x [{k} x {n}]")
        })
    };
    // SAFETY: on success oneDNN has written all m*n outputs (its dst is dense m x n).
    let storage = unsafe { written_by(len, f32, call)? };
    let mut dims = x_dims.to_vec();
    if let Some(last) = dims.last_mut() {
        *last = n;
    }
    Ok((storage, Shape::from(dims)))
}

impl CustomOp2 for Linear {
    fn name(&self) -> &'static str {
        "onednn-linear"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        run((s1, l1), (s2, l2), None)
    }
}

impl CustomOp3 for Linear {
    fn name(&self) -> &'static str {
        "onednn-linear-bias"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        run((s1, l1), (s2, l2), Some((s3, l3)))
    }
}

/// Fewest rows per product (`M`) that [`batched_matmul`] takes. Decode's attention products
/// have a handful: there a oneDNN call wakes OpenMP's workers, whose spinning then slows the
/// rayon-parallel quantized products that follow (q8 decode took 129 instead of 56 ms/token).
pub const MIN_BATCHED_ROWS: usize = 32;

/// `a b` for `a` [B, M, K] and `b` [B, K, N] through oneDNN: bf16 inputs with the product in
/// `out` (bf16 or f32), or f32 inputs and product. Either input may be a strided view (`k.t()` is
/// read in place). `None` where it does not apply: other dtypes or devices, other ranks, fewer
/// than [`MIN_BATCHED_ROWS`] rows, or while gradients are recorded.
pub(crate) fn batched_matmul(
    a: &Tensor,
    b: &Tensor,
    out: DType,
) -> candle_core::Result<Option<Tensor>> {
    let dtype = a.dtype();
    let applies = b.dtype() == dtype
        && matches!(
            (dtype, out),
            (DType::BF16, DType::BF16 | DType::F32) | (DType::F32, DType::F32)
        )
        && a.device().is_cpu()
        && a.rank() == 3
        && b.rank() == 3
        && a.dim(0)? == b.dim(0)?
        && a.dim(2)? == b.dim(1)?
        && a.dim(1)? >= MIN_BATCHED_ROWS
        && !crate::autograd::differentiable()
        && enabled();
    if !applies {
        return Ok(None);
    }
    a.apply_op2_no_bwd(
        b,
        &BatchedMatmul {
            out_f32: out == DType::F32,
        },
    )
    .map(Some)
}

struct BatchedMatmul {
    out_f32: bool,
}

/// The data of a strided bf16 or f32 CPU tensor from its first element, checked to hold every
/// element the strides reach.
fn strided<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<Data<'a>> {
    let (len, data) = match s {
        CpuStorage::BF16(v) => (v.len(), Data::Bf16(&v[..])),
        CpuStorage::F32(v) => (v.len(), Data::F32(&v[..])),
        _ => {
            return Err(candle_core::Error::Msg(format!(
                "oneDNN matmul: {what} must be bf16 or f32, got {:?}",
                s.dtype()
            )))
        }
    };
    let last = l
        .dims()
        .iter()
        .zip(l.stride())
        .map(|(&d, &st)| d.saturating_sub(1) * st)
        .sum::<usize>();
    let start = l.start_offset();
    if l.dims().contains(&0) || start + last >= len {
        return Err(candle_core::Error::Msg(format!(
            "oneDNN matmul: {what} of shape {:?} reaches past its storage",
            l.dims()
        )));
    }
    Ok(match data {
        Data::Bf16(v) => Data::Bf16(&v[start..]),
        Data::F32(v) => Data::F32(&v[start..]),
    })
}

impl CustomOp2 for BatchedMatmul {
    fn name(&self) -> &'static str {
        "onednn-batched-matmul"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (batch, m, k) = l1.shape().dims3()?;
        let (_, _, n) = l2.shape().dims3()?;
        let a = strided(s1, l1, "the left operand")?;
        let b = strided(s2, l2, "the right operand")?;
        if a.is_f32() != b.is_f32() || (a.is_f32() && !self.out_f32) {
            return Err(candle_core::Error::Msg(
                "oneDNN matmul: bf16 x bf16 -> bf16/f32 or f32 x f32 -> f32 only".into(),
            ));
        }
        let strides = |l: &Layout| -> [i64; 3] {
            let s = l.stride();
            [s[0] as i64, s[1] as i64, s[2] as i64]
        };
        let (sa, sb) = (strides(l1), strides(l2));
        let len = batch * m * n;
        let mut err = [0 as c_char; 512];
        let call = |c: *mut std::ffi::c_void| {
            // SAFETY: `a` and `b` hold every element their strides reach (checked by
            // `strided`), `c` has room for batch*m*n outputs of the requested type, and the
            // C side writes only `c` and `err` (within err's length).
            let rc = unsafe {
                graspmolmo_onednn_matmul(
                    batch as i64,
                    m as i64,
                    k as i64,
                    n as i64,
                    i32::from(a.is_f32()),
                    a.ptr(),
                    sa.as_ptr(),
                    b.ptr(),
                    sb.as_ptr(),
                    c,
                    i32::from(self.out_f32),
                    err.as_mut_ptr(),
                    err.len(),
                )
            };
            status(rc, &err, || {
                format!("oneDNN matmul {batch} x [{m} x {k}] x [{k} x {n}]")
            })
        };
        // SAFETY: on success oneDNN has written all batch*m*n outputs (its dst is dense).
        let storage = unsafe { written_by(len, self.out_f32, call)? };
        Ok((storage, Shape::from((batch, m, n))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seeded(shape: &[usize], seed: u64) -> Tensor {
        crate::simd::seeded(shape, 1.0, seed)
    }

    fn rel_err(a: &Tensor, b: &Tensor) -> f32 {
        let scale = crate::simd::max_abs_diff(b, &b.zeros_like().unwrap());
        crate::simd::max_abs_diff(a, b) / scale
    }

    /// oneDNN's linear and batched products against candle's f32 products of the same bf16
    /// values: within the bf16 rounding of the output (f32 accumulation on both sides).
    #[test]
    fn onednn_products_match_candle() {
        if !enabled() {
            eprintln!("skipped: this CPU has no AVX512-BF16, oneDNN is not used here");
            return;
        }
        let f = |t: &Tensor| t.to_dtype(DType::F32).unwrap();
        let (x, w, b) = (
            seeded(&[3, 5, 64], 1),
            seeded(&[40, 64], 2),
            seeded(&[40], 3),
        );
        let want = f(&x)
            .broadcast_matmul(&f(&w).t().unwrap())
            .unwrap()
            .broadcast_add(&f(&b))
            .unwrap();
        let got = linear(&x, &w, Some(&b))
            .unwrap()
            .expect("bf16 on an AVX512-BF16 CPU");
        assert_eq!(got.dims(), &[3, 5, 40]);
        assert!(
            rel_err(&got, &want) < 8e-3,
            "linear: {}",
            rel_err(&got, &want)
        );

        let (q, k) = (seeded(&[6, 40, 32], 4), seeded(&[6, 9, 32], 5));
        let want = f(&q).matmul(&f(&k).t().unwrap()).unwrap();
        for out in [DType::F32, DType::BF16] {
            let got = batched_matmul(&q, &k.t().unwrap(), out)
                .unwrap()
                .expect("applies");
            assert_eq!((got.dims(), got.dtype()), (&[6, 40, 9][..], out));
            assert!(
                rel_err(&got, &want) < 8e-3,
                "matmul {out:?}: {}",
                rel_err(&got, &want)
            );
        }
        let _scope = crate::autograd::AutogradScope::enter();
        assert!(
            linear(&x, &w, None).unwrap().is_none(),
            "gradients keep candle's ops"
        );
    }
}
