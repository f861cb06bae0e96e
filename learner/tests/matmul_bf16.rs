//! The `matmul` setting (learner/src/cpu.rs), in a test process of its own:
//! the precision is process-wide, and the unit tests compare hand-written
//! gradients with autograd's at float32 precision.

use cdp_shared::schema::MatmulPrecision;
use cdp_learner::cpu;
use cdp_learner::reward_model::RewardModel;
use cdp_shared::schema::RewardModelConfig;
use cdp_learner::row_cache::{blocked, ROW_BLOCK};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

/// float32 inputs rounded to bfloat16 and back.
fn rounded(t: &Tensor) -> Tensor {
    t.to_kind(Kind::BFloat16).to_kind(Kind::Float)
}

fn relative(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).norm().double_value(&[]) / b.norm().double_value(&[])
}

#[test]
fn bf16_matmuls_round_their_inputs_keep_rows_independent_or_are_refused_without_hardware() {
    cpu::tune_for_tensors();
    tch::manual_seed(0);
    let (a, w) = (Tensor::randn([256, 300], (Kind::Float, Device::Cpu)), Tensor::randn([300, 300], (Kind::Float, Device::Cpu)));
    if !cpu::has_bf16_matmul() {
        // Without the hardware: asking for bf16 names the setting, auto stays float32.
        let err = cpu::apply_matmul(MatmulPrecision::Bf16, Device::Cpu).unwrap_err().to_string();
        assert!(err.contains("matmul = \"bf16\"") && err.contains("\"fp32\""), "{err}");
        assert!(!cpu::apply_matmul(MatmulPrecision::Auto, Device::Cpu).unwrap());
        // What the check found: libtorch, told to take bf16 anyway, keeps float32 products.
        let full = a.mm(&w);
        if cpu::set_matmul_bf16(true) {
            let forced = a.mm(&w);
            assert!(cpu::set_matmul_bf16(false));
            assert!(relative(&forced, &full) < 1e-5, "bf16 changed the products ({}) on a CPU found without it", relative(&forced, &full));
        }
        return;
    }
    let (ab, wb) = (Tensor::randn([2, 256, 300], (Kind::Float, Device::Cpu)), Tensor::randn([2, 300, 300], (Kind::Float, Device::Cpu)));
    assert!(!cpu::apply_matmul(MatmulPrecision::Fp32, Device::Cpu).unwrap());
    let (full, full_b) = (a.mm(&w), ab.bmm(&wb));
    // What bf16 must compute: the product of the rounded inputs, summed in float32.
    let (want, want_b) = (rounded(&a).mm(&rounded(&w)), rounded(&ab).bmm(&rounded(&wb)));
    assert!(cpu::apply_matmul(MatmulPrecision::Auto, Device::Cpu).unwrap(), "auto takes bf16 on this CPU");
    assert!(!cpu::apply_matmul(MatmulPrecision::Auto, Device::Cuda(0)).unwrap(), "auto leaves CUDA runs at float32");
    assert!(cpu::apply_matmul(MatmulPrecision::Bf16, Device::Cpu).unwrap());
    for (name, got, want, full) in [("mm", a.mm(&w), want, full.shallow_clone()), ("bmm", ab.bmm(&wb), want_b, full_b)] {
        let (to_rounded, to_full) = (relative(&got, &want), relative(&got, &full));
        assert!(to_rounded < 1e-5, "{name}: {to_rounded} from the product of the rounded inputs");
        assert!(to_full > 1e-4 && to_full < 1e-2, "{name}: {to_full} from the float32 product: the setting must take effect, within bfloat16's rounding");
    }
    // The row caches (learner/src/row_cache.rs) rely on a row's value in a
    // block of ROW_BLOCK rows depending on that row alone: so in bfloat16 too.
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let model = RewardModel::new(2, RewardModelConfig::default(), Device::Cpu, &mut rng);
    let states = Tensor::randn([1500, 2], (Kind::Float, Device::Cpu));
    let eval = |rows: &[usize]| {
        let idx = Tensor::from_slice(&rows.iter().map(|&r| r as i64).collect::<Vec<_>>());
        Ok(model.reward(&states.index_select(0, &idx)))
    };
    let all: Vec<usize> = (0..1500).collect();
    let reference = blocked(&all, eval).unwrap();
    for _ in 0..4 {
        let rows: Vec<usize> = (0..rng.random_range(1..3 * ROW_BLOCK)).map(|_| rng.random_range(0..1500)).collect();
        for (&r, v) in rows.iter().zip(blocked(&rows, eval).unwrap()) {
            assert_eq!(v.to_bits(), reference[r].to_bits(), "row {r} among {} rows", rows.len());
        }
    }
    assert!(!cpu::apply_matmul(MatmulPrecision::Fp32, Device::Cpu).unwrap());
    assert!(relative(&a.mm(&w), &full) < 1e-6, "fp32 restores full products");
}
