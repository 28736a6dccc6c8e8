//! CPU autocast: matmuls compute in bf16 from f32 master weights, gradients stay f32, the state is
//! restored when the guard ends.
use wog_nn::autocast::{is_enabled, AutocastGuard};
use wog_nn::{Device, Kind, Tensor};

#[test]
fn bf16_autocast_on_cpu_computes_matmuls_in_bf16_and_keeps_f32_gradients() {
    let w = Tensor::randn([8, 4], (Kind::Float, Device::Cpu)).set_requires_grad(true);
    let x = Tensor::randn([3, 4], (Kind::Float, Device::Cpu));
    assert!(!is_enabled(Device::Cpu));
    let y = {
        let _g = AutocastGuard::new(Device::Cpu, Kind::BFloat16).unwrap();
        assert!(is_enabled(Device::Cpu));
        let y = x.linear::<Tensor>(&w, None);
        assert_eq!(y.kind(), Kind::BFloat16, "linear under autocast computes in bf16");
        // Elementwise ops and reductions keep their inputs' dtype; an f32 loss stays f32.
        y.to_kind(Kind::Float).pow_tensor_scalar(2).mean(Kind::Float)
    };
    assert!(!is_enabled(Device::Cpu), "the guard restores the previous state");
    y.backward();
    let g = w.grad();
    assert_eq!(g.kind(), Kind::Float, "f32 master weights get f32 gradients");
    // The bf16 result is close to, but not bit-equal with, the f32 one.
    let y32 = x.linear::<Tensor>(&w, None).pow_tensor_scalar(2).mean(Kind::Float);
    let (a, b) = (f64::try_from(&y).unwrap(), f64::try_from(&y32).unwrap());
    assert!((a - b).abs() / b.abs() < 0.05 && a != b, "{a} vs {b}");
    assert!(AutocastGuard::new(Device::Cpu, Kind::Int64).is_err());
}
