// The one libtorch setting tch does not expose: the precision oneDNN may use
// for float32 matmuls on the CPU (learner/src/cpu.rs, `matmul_bf16`).
#include <ATen/Context.h>

extern "C" int cdp_set_cpu_matmul_bf16(int on) {
  try {
    at::globalContext().setFloat32Precision(
        at::Float32Backend::MKLDNN, at::Float32Op::MATMUL,
        on ? at::Float32Precision::BF16 : at::Float32Precision::IEEE);
    return 1;
  } catch (...) {
    return 0;
  }
}
