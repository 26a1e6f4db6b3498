//! MonoFormer's blocks, one file each, in the order data flows through them.

pub mod acm;
pub mod fusion;
pub mod head;
pub mod reassemble;
pub mod resnet;
pub mod vit;
