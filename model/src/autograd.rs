//! The autograd switch: inside an [`AutogradScope`] Molmo's forwards on this thread use ops with
//! a backward pass (training); outside, the fused inference kernels of `ops` and
//! `onednn`, which have none.

thread_local! {
    static DIFFERENTIABLE: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// While alive, Molmo forwards on this thread use ops that have a backward pass: candle's fused
/// softmax, layer norm, RMS norm and rotary kernels have none, so training swaps in the composed
/// versions (same math, slower). Inference never needs it.
pub struct AutogradScope {
    previous: bool,
}

impl AutogradScope {
    pub fn enter() -> Self {
        Self {
            previous: DIFFERENTIABLE.with(|d| d.replace(true)),
        }
    }
}

impl Drop for AutogradScope {
    fn drop(&mut self) {
        DIFFERENTIABLE.with(|d| d.set(self.previous));
    }
}

/// True inside an [`AutogradScope`] on this thread.
pub(crate) fn differentiable() -> bool {
    DIFFERENTIABLE.with(|d| d.get())
}
