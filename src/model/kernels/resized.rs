//! The decoder's blocks, bilinear upsampling then a 3×3 convolution, as one operation on the Flex
//! CPU device where the convolution runs as an implicit GEMM ([`super::implicit`]): the forward
//! pass resizes each image straight into the convolution's padded planes, which the operation keeps
//! for its backward pass instead of the resized batch; the backward pass folds the LeakyReLU's
//! derivative into its copy of the output gradient and resizes the input gradient back (the
//! adjoint) straight from the padded grid. The resized batch, its gradient and their copies into
//! and out of padded planes are never written.

use std::sync::Arc;

use burn::nn::conv::Conv2d;
use burn::prelude::*;
use burn_autodiff::Autodiff;
use burn_autodiff::NodeId;
use burn_autodiff::checkpoint::base::Checkpointer;
use burn_autodiff::checkpoint::strategy::{
    BalancedCheckpointing, CheckpointStrategy, NoCheckpointing,
};
use burn_autodiff::grads::Gradients;
use burn_autodiff::ops::{Backward, Ops, OpsKind};
use burn_backend::TensorMetadata;
use burn_dispatch::{DispatchKindConversion, DispatchTensor};
use burn_flex::{Flex, FlexTensor};

use super::geometry::ConvGeometry;
use super::implicit::{self, PaddedInputs};
use super::{flex_tensor, kernel_parameters, on, register_gradients, values};

/// What one fused block does besides its tensors: the input's spatial size, the convolution's
/// geometry (at the resized size) and, if it ends in a LeakyReLU, that activation's slope.
#[derive(Debug, Clone, Copy)]
struct Block {
    from: [usize; 2],
    geometry: ConvGeometry,
    slope: Option<f32>,
}

/// `conv` on `x` resized to `size`, then a LeakyReLU of negative slope `slope` if given, as one
/// operation; `None` where it does not apply (layer shape, stride, device, or a convolution that
/// does not run as an implicit GEMM).
pub(super) fn fused(
    conv: &Conv2d,
    x: &Tensor<4>,
    size: [usize; 2],
    slope: Option<f32>,
) -> Option<Tensor<4>> {
    let (weight, bias) = kernel_parameters(conv, x)?;
    let [batch, in_channels, h, w] = x.dims();
    let geometry = ConvGeometry {
        batch,
        in_channels,
        height: size[0],
        width: size[1],
        out_channels: weight.dims()[0],
        stride: 1,
    };
    if conv.stride != [1, 1] || !super::host::runs_implicit(&geometry) {
        return None;
    }
    let block = Block {
        from: [h, w],
        geometry,
        slope,
    };
    tracked::<NoCheckpointing>(x, &weight, &bias, block)
        .or_else(|| tracked::<BalancedCheckpointing>(x, &weight, &bias, block))
        .or_else(|| {
            let (x, weight, bias) = (
                on::<Flex, 4>(x)?,
                on::<Flex, 4>(&weight)?,
                on::<Flex, 1>(&bias)?,
            );
            Some(Tensor::from_primitive::<Flex>(
                forward(&x, &weight, &bias, block).0,
            ))
        })
}

/// The block's output and the padded planes its backward pass reads.
fn forward(
    x: &FlexTensor,
    weight: &FlexTensor,
    bias: &FlexTensor,
    block: Block,
) -> (FlexTensor, PaddedInputs) {
    let g = block.geometry;
    let (output, inputs) = implicit::resized_forward(
        &values(x),
        block.from,
        (&values(weight), &values(bias)),
        g,
        block.slope,
    );
    let shape = [g.batch, g.out_channels, g.height, g.width];
    (flex_tensor(output, shape), inputs)
}

/// The backward step of [`fused`] on the autodiff Flex device: parents are input, weight and
/// bias; the state holds the checkpointed weight, the block, the padded inputs and, for a fused
/// activation, the output (whose sign gives the activation's derivative).
#[derive(Debug)]
struct ResizedConvBackward;

impl Backward<Flex, 3> for ResizedConvBackward {
    type State = (NodeId, Block, Arc<PaddedInputs>, Option<FlexTensor>);

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let grad = grads.consume::<Flex>(&ops.node);
        let (weight_id, block, inputs, output) = ops.state;
        let weight: FlexTensor = checkpointer.retrieve_node_output(weight_id);
        let output = output.as_ref().map(values);
        let activation = output.as_deref().zip(block.slope);
        let [input_node, weight_node, bias_node] = ops.parents;
        let gradients = implicit::resized_backward(
            &inputs,
            block.from,
            &values(&weight),
            (&values(&grad), activation),
            block.geometry,
            input_node.is_some(),
        );
        let g = block.geometry;
        let input_shape = [g.batch, g.in_channels, block.from[0], block.from[1]].into();
        let nodes = [input_node, weight_node, bias_node].map(|node| node.map(|n| n.id));
        register_gradients(grads, nodes, gradients, (input_shape, weight.shape()));
    }
}

/// [`fused`] on the autodiff Flex device with checkpointing strategy `C`, or `None` when the
/// tensors are not there.
fn tracked<C: CheckpointStrategy>(
    x: &Tensor<4>,
    weight: &Tensor<4>,
    bias: &Tensor<1>,
    block: Block,
) -> Option<Tensor<4>>
where
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    let x = on::<Autodiff<Flex, C>, 4>(x)?;
    let weight = on::<Autodiff<Flex, C>, 4>(weight)?;
    let bias = on::<Autodiff<Flex, C>, 1>(bias)?;
    let run = || forward(x.primitive(), weight.primitive(), bias.primitive(), block);
    let output = match ResizedConvBackward
        .prepare::<C>([x.node(), weight.node(), bias.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(mut prep) => {
            let weight_id = prep.checkpoint(&weight);
            let (output, inputs) = run();
            let activated = block.slope.map(|_| output.clone());
            prep.finish((weight_id, block, Arc::new(inputs), activated), output)
        }
        OpsKind::UnTracked(prep) => prep.finish(run().0),
    };
    Some(Tensor::from_primitive::<Autodiff<Flex, C>>(output))
}
