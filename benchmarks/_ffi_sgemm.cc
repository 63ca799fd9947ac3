// A jax.ffi custom call into a Fortran-interface float32 GEMM chosen at run time.
//
// reachjax_ffi_sgemm(a, b; trans_b) -> a @ b (trans_b = 0) or a @ b^T (trans_b = 1), all
// row-major float32: a (m, k), b (k, n) or (n, k), out (m, n). The GEMM is the function
// pointer handed to reachjax_set_sgemm (sgemm_ of OpenBLAS, MKL, ...), called as column-major
// out^T = op(b)^T a^T. Built and loaded by benchmarks/ffi_gemm.py.
#include <cstdint>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

using Sgemm = void (*)(const char*, const char*, const int*, const int*, const int*, const float*,
                       const float*, const int*, const float*, const int*, const float*, float*,
                       const int*);

static Sgemm sgemm = nullptr;

extern "C" void reachjax_set_sgemm(void* fn) { sgemm = reinterpret_cast<Sgemm>(fn); }

static ffi::Error Gemm(ffi::Buffer<ffi::F32> a, ffi::Buffer<ffi::F32> b,
                       ffi::ResultBuffer<ffi::F32> out, int32_t trans_b) {
  if (sgemm == nullptr) {
    return ffi::Error(ffi::ErrorCode::kFailedPrecondition, "reachjax_set_sgemm was not called");
  }
  auto ad = a.dimensions();
  auto bd = b.dimensions();
  if (ad.size() != 2 || bd.size() != 2) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "a and b must be matrices");
  }
  const int m = static_cast<int>(ad[0]), k = static_cast<int>(ad[1]);
  const int n = static_cast<int>(trans_b ? bd[0] : bd[1]);
  if ((trans_b ? bd[1] : bd[0]) != ad[1]) {
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "inner dimensions differ");
  }
  const float one = 1.0f, zero = 0.0f;
  const int ldb = trans_b ? k : n;
  sgemm(trans_b ? "T" : "N", "N", &n, &m, &k, &one, b.typed_data(), &ldb, a.typed_data(), &k, &zero,
        out->typed_data(), &n);
  return ffi::Error::Success();
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(ReachjaxFfiSgemm, Gemm,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int32_t>("trans_b"));
