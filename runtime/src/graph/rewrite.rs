//! One mechanism for every rewrite rule: a rule looks at one node of a graph and may propose a
//! [`Rewrite`] (the nodes it takes, the nodes it puts in their places); a stage runs its rules
//! in order, each over every node in order, and a rewrite lands only if none of the nodes it
//! takes was taken by an earlier one. So overlaps are settled by one rule: list order first,
//! then node order. A rule that has a fallback for a taken node (a norm that can also be fused
//! without the residual Add another norm took) checks [`Claims`] itself.

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap, HashSet};

use tract_onnx::pb::{GraphProto, ModelProto, NodeProto, TensorProto};

use super::index::{splice, GraphIndex};
use crate::{Error, Result};

/// What one rule does at one place.
#[derive(Debug, Clone)]
pub(crate) struct Rewrite {
    /// Every node taken: replaced or removed.
    pub taken: Vec<usize>,
    /// New nodes and the index (one of `taken`) each takes the place of; several at one index
    /// go there in this order. A node placed at the last taken node's place sees every input
    /// the taken nodes saw.
    pub placed: Vec<(usize, NodeProto)>,
    /// What to count in the stage's report (a rule may count several things).
    pub counts: Vec<&'static str>,
    /// Constants the new nodes read that the graph does not have yet (a norm's unit scale
    /// where the export dropped a multiplication by one). Names must be fresh.
    pub initializers: Vec<TensorProto>,
}

impl Rewrite {
    /// `node` in the place of `at`, the other `taken` nodes removed; counted as `count`.
    pub fn one(node: NodeProto, at: usize, taken: Vec<usize>, count: &'static str) -> Rewrite {
        debug_assert!(taken.contains(&at));
        Rewrite { taken, placed: vec![(at, node)], counts: vec![count], initializers: vec![] }
    }

    pub fn counting(mut self, count: &'static str) -> Rewrite {
        self.counts.push(count);
        self
    }

    pub fn with_initializers(mut self, initializers: Vec<TensorProto>) -> Rewrite {
        self.initializers.extend(initializers);
        self
    }
}

/// The nodes earlier rewrites of a stage took.
#[derive(Debug, Default)]
pub(crate) struct Claims(HashSet<usize>);

impl Claims {
    pub fn free(&self, nodes: &[usize]) -> bool {
        nodes.iter().all(|n| !self.0.contains(n))
    }
}

/// What a rule makes of one node.
#[derive(Debug)]
pub(crate) enum Outcome {
    /// Not this rule's pattern.
    No,
    Rewrite(Rewrite),
    /// The rule's pattern, but it cannot be taken: why (reported, e.g. "left to tract").
    Refused(String),
}

impl From<Option<Rewrite>> for Outcome {
    fn from(r: Option<Rewrite>) -> Self {
        r.map_or(Outcome::No, Outcome::Rewrite)
    }
}

/// One rewrite rule: its name (in reports and tests) and its matcher.
pub(crate) trait Rule: Sync {
    fn name(&self) -> &'static str;
    /// What the rule makes of node `at`. `claims` holds what earlier rewrites of the stage took
    /// (the stage refuses a rewrite that takes any of it anyway).
    fn apply(&self, g: &GraphProto, ix: &GraphIndex, at: usize, claims: &Claims) -> Outcome;
}

/// Counts by name of what a stage did.
pub(crate) type Counts = BTreeMap<&'static str, usize>;

/// What a stage did: the counts, and the (node, reason) of every refusal.
#[derive(Debug, Default)]
pub(crate) struct StageReport {
    pub counts: Counts,
    pub refused: Vec<(String, String)>,
}

impl StageReport {
    pub fn count(&self, what: &str) -> usize {
        self.counts.get(what).copied().unwrap_or(0)
    }
}

/// Runs `rules` over `model` (see the module documentation) and splices the result: in place
/// when the model is owned, into a copy when it is borrowed.
pub(crate) fn run_stage(
    model: Cow<'_, ModelProto>,
    rules: &[&dyn Rule],
) -> Result<(ModelProto, StageReport)> {
    let g = model.graph.as_ref().ok_or_else(|| Error::Prepare("the model has no graph".into()))?;
    let ix = GraphIndex::new(g);
    let mut claims = Claims::default();
    let mut replacement: HashMap<usize, Vec<NodeProto>> = HashMap::new();
    let mut report = StageReport::default();
    let mut initializers = vec![];
    for rule in rules {
        for at in 0..g.node.len() {
            if claims.0.contains(&at) {
                continue;
            }
            let rw = match rule.apply(g, &ix, at, &claims) {
                Outcome::No => continue,
                Outcome::Refused(why) => {
                    report
                        .refused
                        .push((g.node[at].name.clone(), format!("{}: {why}", rule.name())));
                    continue;
                }
                Outcome::Rewrite(rw) => rw,
            };
            if !claims.free(&rw.taken) || rw.placed.iter().any(|(i, _)| !rw.taken.contains(i)) {
                continue;
            }
            claims.0.extend(rw.taken.iter().copied());
            initializers.extend(rw.initializers);
            for (i, node) in rw.placed {
                replacement.entry(i).or_default().push(node);
            }
            for c in rw.counts {
                *report.counts.entry(c).or_default() += 1;
            }
        }
    }
    let removed: HashSet<usize> =
        claims.0.iter().copied().filter(|i| !replacement.contains_key(i)).collect();
    drop(ix);
    Ok((splice(model.into_owned(), replacement, &removed, initializers), report))
}
