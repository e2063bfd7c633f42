// y = x W^T (+ b) in bf16 (f32 accumulation) or f32 through oneDNN's matmul primitive, which
// picks AMX / AVX512-BF16 / AVX-512 kernels at run time. Built only with graspmolmo-model's `onednn` feature.
#include <oneapi/dnnl/dnnl.hpp>

#include <cstdint>
#include <cstdio>
#include <cstring>
#include <exception>

namespace {

dnnl::engine& cpu_engine() {
    static dnnl::engine engine(dnnl::engine::kind::cpu, 0);
    return engine;
}

void write_error(char* err, size_t err_len, const char* what) {
    if (err != nullptr && err_len > 0) {
        std::snprintf(err, err_len, "%s", what);
    }
}

// Runs f, turning a oneDNN (or any C++) exception into status 1 and its message in err.
template <typename F>
int guarded(char* err, size_t err_len, F&& f) {
    try {
        f();
        return 0;
    } catch (const std::exception& e) {
        write_error(err, err_len, e.what());
        return 1;
    } catch (...) {
        write_error(err, err_len, "unknown oneDNN failure");
        return 1;
    }
}

}  // namespace

// x: [m, k] row-major; w: [n, k] row-major (the Hugging Face layout of a linear's weight);
// bias: [n] or null; y: [m, n] row-major; all f32 (f32 = 1) or all bf16 (f32 = 0).
// Returns 0, or 1 with a message in err.
extern "C" int graspmolmo_onednn_linear(int64_t m, int64_t k, int64_t n, int f32, const void* x,
                                        const void* w, const void* bias, void* y, char* err,
                                        size_t err_len) {
    using dnnl::memory;
    return guarded(err, err_len, [&] {
        dnnl::engine& engine = cpu_engine();
        thread_local dnnl::stream stream(engine);
        const auto dt = f32 != 0 ? memory::data_type::f32 : memory::data_type::bf16;
        memory::desc x_md({m, k}, dt, {k, 1});
        memory::desc w_md({k, n}, dt, {1, k});  // W^T read in place through its strides
        memory::desc y_md({m, n}, dt, {n, 1});
        memory::desc b_md({1, n}, dt, {n, 1});
        auto desc = bias != nullptr ? dnnl::matmul::desc(x_md, w_md, b_md, y_md)
                                    : dnnl::matmul::desc(x_md, w_md, y_md);
        dnnl::matmul::primitive_desc pd(desc, engine);
        dnnl::matmul op(pd);
        memory x_mem(x_md, engine, const_cast<void*>(x));
        memory w_mem(w_md, engine, const_cast<void*>(w));
        memory y_mem(y_md, engine, y);
        if (bias != nullptr) {
            memory b_mem(b_md, engine, const_cast<void*>(bias));
            op.execute(stream, {{DNNL_ARG_SRC, x_mem},
                                {DNNL_ARG_WEIGHTS, w_mem},
                                {DNNL_ARG_BIAS, b_mem},
                                {DNNL_ARG_DST, y_mem}});
        } else {
            op.execute(stream, {{DNNL_ARG_SRC, x_mem}, {DNNL_ARG_WEIGHTS, w_mem}, {DNNL_ARG_DST, y_mem}});
        }
        stream.wait();
    });
}

// c[i] = a[i] b[i] for i < batch, a: [batch, m, k] and b: [batch, k, n] read through their
// element strides (batch, row, column), so a transposed view needs no copy; c: [batch, m, n]
// contiguous. a and b are bf16 (ab_f32 = 0) or f32 (ab_f32 = 1), c is bf16 (c_f32 = 0) or f32
// (c_f32 = 1). Returns 0, or 1 with a message in err.
extern "C" int graspmolmo_onednn_matmul(int64_t batch, int64_t m, int64_t k, int64_t n, int ab_f32,
                                        const void* a, const int64_t* a_strides, const void* b,
                                        const int64_t* b_strides, void* c, int c_f32, char* err,
                                        size_t err_len) {
    using dnnl::memory;
    return guarded(err, err_len, [&] {
        dnnl::engine& engine = cpu_engine();
        thread_local dnnl::stream stream(engine);
        const auto f32 = memory::data_type::f32;
        const auto bf16 = memory::data_type::bf16;
        const auto ab = ab_f32 != 0 ? f32 : bf16;
        memory::desc a_md({batch, m, k}, ab, {a_strides[0], a_strides[1], a_strides[2]});
        memory::desc b_md({batch, k, n}, ab, {b_strides[0], b_strides[1], b_strides[2]});
        memory::desc c_md({batch, m, n}, c_f32 != 0 ? f32 : bf16, {m * n, n, 1});
        dnnl::matmul::primitive_desc pd(dnnl::matmul::desc(a_md, b_md, c_md), engine);
        dnnl::matmul op(pd);
        memory a_mem(a_md, engine, const_cast<void*>(a));
        memory b_mem(b_md, engine, const_cast<void*>(b));
        memory c_mem(c_md, engine, c);
        op.execute(stream, {{DNNL_ARG_SRC, a_mem}, {DNNL_ARG_WEIGHTS, b_mem}, {DNNL_ARG_DST, c_mem}});
        stream.wait();
    });
}

// The implementation oneDNN picks for a bf16 linear of this size (for logs and benchmarks).
extern "C" int graspmolmo_onednn_impl(int64_t m, int64_t k, int64_t n, char* out, size_t out_len) {
    using dnnl::memory;
    try {
        const auto bf16 = memory::data_type::bf16;
        memory::desc x_md({m, k}, bf16, {k, 1});
        memory::desc w_md({k, n}, bf16, {1, k});
        memory::desc y_md({m, n}, bf16, {n, 1});
        dnnl::matmul::primitive_desc pd(dnnl::matmul::desc(x_md, w_md, y_md), cpu_engine());
        write_error(out, out_len, pd.impl_info_str());
        return 0;
    } catch (const std::exception& e) {
        write_error(out, out_len, e.what());
        return 1;
    }
}
