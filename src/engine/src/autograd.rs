//! Reverse-mode differentiation over the tape that tensors carry.
//!
//! `grad(loss, wrt, create_graph)` first marks the tensors that lie on a path from a
//! tensor of `wrt` to `loss` (candle's marking), then walks the recorded ops once, in
//! reverse topological order, handing each marked op the gradient of its output and which
//! inputs are marked, and adding what it returns into those inputs' gradients. Ops off
//! every such path are never differentiated: the gradient penalty's gradient with respect
//! to the critic's input computes no weight gradients. Gradients are dropped as soon as
//! their op has consumed them.
//! With `create_graph`, the backward ops are themselves recorded, so the returned
//! gradients can be differentiated again.

use crate::error::{EngineError, Result};
use crate::ops::elementwise::add;
use crate::tensor::{no_grad, Tensor};
use std::collections::{HashMap, HashSet};

/// Gradients of the scalar `loss` with respect to each of `wrt` (zeros where no path).
pub fn grad(loss: &Tensor, wrt: &[&Tensor], create_graph: bool) -> Result<Vec<Tensor>> {
    let seed = scalar_seed(loss)?;
    grad_with_seed(loss, &seed, wrt, create_graph)
}

/// Like [`grad`] for a tensor of any shape, with the output gradient given.
pub fn grad_with_seed(out: &Tensor, seed: &Tensor, wrt: &[&Tensor], create_graph: bool) -> Result<Vec<Tensor>> {
    let parts = if create_graph { walk(out, seed, wrt, false)? } else { no_grad(|| walk(out, seed, wrt, false))? };
    wrt.iter()
        .zip(parts)
        .map(|(t, mut p)| match p.pop() {
            Some(g) => Ok(g),
            None => Tensor::zeros(t.shape()),
        })
        .collect()
}

/// The gradient of the scalar `loss` with respect to each of `wrt` as the list of its
/// contributions, one per use of that tensor, in the order [`grad`] would add them
/// (empty where no path). For a consumer that sums them itself: Adam does, in its one
/// dispatch, which saves an add per extra use of a parameter. Leaves only; a wanted
/// tensor made by an op gets its summed gradient as one part. Not taped.
pub fn grad_parts(loss: &Tensor, wrt: &[&Tensor]) -> Result<Vec<Vec<Tensor>>> {
    let seed = scalar_seed(loss)?;
    no_grad(|| walk(loss, &seed, wrt, true))
}

fn scalar_seed(loss: &Tensor) -> Result<Tensor> {
    if loss.numel() != 1 {
        return Err(EngineError::Shape {
            op: "grad".into(),
            msg: format!("loss must have one element, has shape {:?}", loss.shape()),
        });
    }
    crate::ops::elementwise::full(loss.shape(), 1.0)
}

/// The reverse walk: per tensor of `wrt`, its gradient (one summed part) or, with
/// `parts` and for leaves, its contributions unsummed.
fn walk(out: &Tensor, seed: &Tensor, wrt: &[&Tensor], parts: bool) -> Result<Vec<Vec<Tensor>>> {
    let order = topo_order(out);
    let wanted: HashSet<u64> = wrt.iter().map(|t| t.id()).collect();
    // Inputs come before their users in `order`, so one forward sweep marks every
    // tensor from which a wanted one can be reached. The unfused path (kept for
    // comparison) marks every tracked tensor, as the engine did before.
    let prune = crate::device::fused();
    let mut marked: HashSet<u64> = HashSet::new();
    for t in &order {
        let on_path = !prune
            || wanted.contains(&t.id())
            || t.node().is_some_and(|n| n.inputs.iter().any(|i| marked.contains(&i.id())));
        if on_path {
            marked.insert(t.id());
        }
    }
    let mut grads: HashMap<u64, Tensor> = HashMap::new();
    let mut found: HashMap<u64, Vec<Tensor>> = HashMap::new();
    grads.insert(out.id(), seed.clone());
    for t in order.iter().rev() {
        let Some(g) = grads.remove(&t.id()) else { continue };
        if wanted.contains(&t.id()) {
            found.insert(t.id(), vec![g.clone()]);
        }
        let Some(node) = t.node() else { continue };
        let needs: Vec<bool> = node.inputs.iter().map(|i| i.requires_grad() && marked.contains(&i.id())).collect();
        if !needs.contains(&true) {
            continue;
        }
        let input_grads = (node.backward)(t, &g, &needs)?;
        if input_grads.len() != node.inputs.len() {
            return Err(EngineError::Shape {
                op: format!("backward of {}", node.op),
                msg: format!("{} gradients for {} inputs", input_grads.len(), node.inputs.len()),
            });
        }
        for ((input, ig), need) in node.inputs.iter().zip(input_grads).zip(needs) {
            let Some(ig) = ig.filter(|_| need) else { continue };
            if ig.shape() != input.shape() {
                return Err(EngineError::Shape {
                    op: format!("backward of {}", node.op),
                    msg: format!("gradient shape {:?} for input {:?}", ig.shape(), input.shape()),
                });
            }
            if parts && input.node().is_none() && wanted.contains(&input.id()) {
                found.entry(input.id()).or_default().push(ig);
                continue;
            }
            let sum = match grads.remove(&input.id()) {
                Some(prev) => add(&prev, &ig)?,
                None => ig,
            };
            grads.insert(input.id(), sum);
        }
    }
    Ok(wrt.iter().map(|t| found.get(&t.id()).cloned().unwrap_or_default()).collect())
}

/// Tensors reachable from `out` through tracked inputs, inputs before their users.
fn topo_order(out: &Tensor) -> Vec<Tensor> {
    let mut order = Vec::new();
    let mut seen = HashSet::new();
    // Iterative DFS: deep graphs (long chains of elementwise ops) must not overflow the stack.
    let mut stack: Vec<(Tensor, bool)> = vec![(out.clone(), false)];
    while let Some((t, expanded)) = stack.pop() {
        if expanded {
            order.push(t);
            continue;
        }
        if !seen.insert(t.id()) {
            continue;
        }
        stack.push((t.clone(), true));
        if let Some(node) = t.node() {
            for i in &node.inputs {
                if i.requires_grad() && !seen.contains(&i.id()) {
                    stack.push((i.clone(), false));
                }
            }
        }
    }
    order
}
