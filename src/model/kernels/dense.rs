//! A stack of dense layers (`x·W + b`, each optionally followed by a LeakyReLU) run over blocks of
//! rows on the hand-written products, for inference: the planner pushes ten thousand candidate
//! actions at a time through the transition MLP, whose activations (`[K, 128]`, 5 MB each at
//! K = 10,000) do not fit in cache when each layer runs over every row before the next starts, as
//! burn's layers do (a product, then a bias pass, then a mask-and-select pass per layer). Here a
//! block of [`BLOCK_ROWS`] rows goes through every layer in two buffers that stay in L1/L2, with
//! the bias and the activation applied by the products as they store each value (an
//! [`Epilogue`]), and the blocks run in parallel. The input comes in parts (the state and the
//! action), joined block by block.

use rayon::prelude::*;

use super::host::Products;
use super::tiling::Epilogue;

/// Rows per block: a multiple of both products' panel height (6), small enough that two
/// 128-wide buffers (2 × 96 × 128 × 4 bytes = 96 KB) stay in L2 beside the weights, large enough
/// to amortise packing and to give each of a few threads many blocks at K in the thousands.
const BLOCK_ROWS: usize = 96;

/// One layer on the host: `weight` is `[inputs, outputs]` row-major (burn's `Linear` layout).
#[derive(Debug, Clone)]
pub(super) struct HostDense {
    /// `[inputs, outputs]`, row-major.
    pub weight: Vec<f32>,
    /// `[outputs]`.
    pub bias: Vec<f32>,
    /// Input features.
    pub inputs: usize,
    /// Output features.
    pub outputs: usize,
    /// LeakyReLU's negative slope after the layer, if it has one.
    pub slope: Option<f32>,
}

/// The rows of `x` through every layer in turn: `[rows, last.outputs]`. `x` is given as parts
/// side by side (each `(values, width)`, row-major, `rows` rows each; their widths summing to
/// `layers[0].inputs`), so that a caller with the state and the action apart need not join them
/// first: each block joins its own rows in cache. The layers' widths must chain (checked).
pub(super) fn stack_forward(
    products: Products,
    x: &[(&[f32], usize)],
    layers: &[HostDense],
) -> Vec<f32> {
    let (first, last) = (&layers[0], &layers[layers.len() - 1]);
    let width: usize = x.iter().map(|&(_, w)| w).sum();
    let rows = x.first().map_or(0, |&(values, w)| values.len() / w.max(1));
    assert!(
        layers.windows(2).all(|w| w[0].outputs == w[1].inputs)
            && layers
                .iter()
                .all(|l| l.weight.len() == l.inputs * l.outputs && l.bias.len() == l.outputs)
            && width == first.inputs
            && x.iter().all(|&(values, w)| values.len() == rows * w),
        "dense layers or input parts whose sizes do not chain"
    );
    let widest = layers.iter().map(|l| l.outputs).max().unwrap_or(0);
    // Where each row of each weight starts: the products read `B` through row starts.
    let weight_rows: Vec<Vec<usize>> = layers
        .iter()
        .map(|l| (0..l.inputs).map(|r| r * l.outputs).collect())
        .collect();
    let product_rows = match products {
        Products::Avx512 => super::avx512::product_rows,
        Products::Avx2 => super::avx2::product_rows,
    };
    let mut out = vec![0.0f32; rows * last.outputs];
    out.par_chunks_mut(BLOCK_ROWS * last.outputs)
        .enumerate()
        .for_each(|(block, out)| {
            let m = out.len() / last.outputs;
            let block_rows = block * BLOCK_ROWS..block * BLOCK_ROWS + m;
            let joined;
            let input: &[f32] = match x {
                [(values, w)] => &values[block_rows.start * w..block_rows.end * w],
                parts => {
                    joined = join_rows(parts, block_rows, width);
                    &joined
                }
            };
            let mut buffers = [vec![0.0f32; m * widest], vec![0.0f32; m * widest]];
            let mut from_input = true;
            for (i, (layer, b_rows)) in layers.iter().zip(&weight_rows).enumerate() {
                let [read, write] = &mut buffers;
                let a: &[f32] = if from_input { input } else { read };
                let c: &mut [f32] = if i + 1 == layers.len() { out } else { write };
                let c = &mut c[..m * layer.outputs];
                let epilogue = Epilogue {
                    bias: Some(&layer.bias),
                    slope: layer.slope,
                };
                // SAFETY: `products` came from `host::products` (the caller's: the CPU has the
                // kernel's features), `a` holds `m` rows of `layer.inputs` values, `b_rows`
                // address the weight's rows of `layer.outputs` values each, `c` holds `m`
                // rows of `layer.outputs` and the bias `layer.outputs` values.
                unsafe {
                    product_rows(
                        (m, layer.outputs),
                        (a, layer.inputs),
                        (&layer.weight, b_rows),
                        (c, layer.outputs),
                        epilogue,
                    );
                }
                if i + 1 < layers.len() {
                    buffers.swap(0, 1);
                    from_input = false;
                }
            }
        });
    out
}

/// Rows `rows` of the parts side by side: `[rows.len(), width]`.
fn join_rows(parts: &[(&[f32], usize)], rows: std::ops::Range<usize>, width: usize) -> Vec<f32> {
    let mut joined = Vec::with_capacity(rows.len() * width);
    for row in rows {
        for &(values, w) in parts {
            joined.extend_from_slice(&values[row * w..][..w]);
        }
    }
    joined
}

#[cfg(test)]
mod tests {
    use super::super::host::products;
    use super::super::host::tests::{assert_close, values};
    use super::*;

    /// The stack by the definition, one row and one output at a time.
    fn by_definition(x: &[f32], layers: &[HostDense]) -> Vec<f32> {
        let mut rows: Vec<Vec<f32>> = x.chunks(layers[0].inputs).map(<[f32]>::to_vec).collect();
        for layer in layers {
            rows = rows
                .iter()
                .map(|row| {
                    (0..layer.outputs)
                        .map(|o| {
                            let sum: f32 = (0..layer.inputs)
                                .map(|i| row[i] * layer.weight[i * layer.outputs + o])
                                .sum::<f32>()
                                + layer.bias[o];
                            match layer.slope {
                                Some(slope) if sum < 0.0 => slope * sum,
                                _ => sum,
                            }
                        })
                        .collect()
                })
                .collect();
        }
        rows.concat()
    }

    fn layer(inputs: usize, outputs: usize, slope: Option<f32>, seed: u32) -> HostDense {
        HostDense {
            weight: values(inputs * outputs, seed),
            bias: values(outputs, seed + 1),
            inputs,
            outputs,
            slope,
        }
    }

    /// The transition's shape (15 → 64 → 128 → 128 → 16, the last without activation), over row
    /// counts below, at and across block boundaries, and widths that are not multiples of a
    /// product's strip: every block's rows land where they belong, every layer's bias and
    /// activation apply (in the products' epilogue), and an input given in parts is joined in
    /// the right order.
    #[test]
    fn the_stack_gives_the_definitions_values_for_every_row_count() {
        let Some(products) = products() else {
            return;
        };
        let layers = [
            layer(15, 64, Some(0.01), 1),
            layer(64, 128, Some(0.01), 3),
            layer(128, 128, Some(0.2), 5),
            layer(128, 16, None, 7),
        ];
        for rows in [1, 5, 6, 95, 96, 97, 250] {
            let x = values(rows * 15, 11 + rows as u32);
            let ours = stack_forward(products, &[(&x, 15)], &layers);
            assert_eq!(ours.len(), rows * 16);
            assert_close(&ours, &by_definition(&x, &layers), &format!("{rows} rows"));
            // The same input as a state of 8 and an action of 7 side by side: joined block by
            // block, the same values bit for bit.
            let (state, action): (Vec<f32>, Vec<f32>) = (
                x.chunks(15).flat_map(|row| row[..8].to_vec()).collect(),
                x.chunks(15).flat_map(|row| row[8..].to_vec()).collect(),
            );
            let parts = stack_forward(products, &[(&state, 8), (&action, 7)], &layers);
            assert_eq!(parts, ours, "{rows} rows given in two parts");
        }
        let odd = [layer(7, 19, Some(0.01), 21), layer(19, 3, None, 23)];
        let x = values(100 * 7, 25);
        assert_close(
            &stack_forward(products, &[(&x, 7)], &odd),
            &by_definition(&x, &odd),
            "odd widths",
        );
    }
}
