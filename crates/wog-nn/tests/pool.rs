//! `pool_token_grid`: 9×9 patch tokens pooled to 3×3 are the means of the 3×3 blocks, in row-major order.
use wog_nn::layers::pool_token_grid;
use wog_nn::{Kind, Tensor};

#[test]
fn pooled_tokens_are_block_means() {
    let x = Tensor::randn([2, 81, 5], (Kind::Float, wog_nn::Device::Cpu));
    let y = pool_token_grid(&x, 3).unwrap();
    assert_eq!(y.size(), vec![2, 9, 5]);
    let grid = x.view([2, 9, 9, 5]);
    for (r, c) in [(0i64, 0i64), (1, 2), (2, 1)] {
        let block = grid.narrow(1, 3 * r, 3).narrow(2, 3 * c, 3).mean_dim([1i64, 2].as_slice(), false, Kind::Float);
        let got = y.select(1, 3 * r + c);
        assert!(f64::try_from((got - block).abs().max()).unwrap() < 1e-6);
    }
    assert_eq!(pool_token_grid(&x, 9).unwrap().size(), vec![2, 81, 5]);
    assert!(pool_token_grid(&Tensor::zeros([1, 80, 5], (Kind::Float, wog_nn::Device::Cpu)), 3).is_err());
}
