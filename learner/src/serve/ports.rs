//! The served learner's ends of the run's streams, and its policy publish.

use std::time::Instant;

use anyhow::{Context, Result};
use cdp_shared::ipc::{BatchIn, Inbox, Node, Outbox, PolicyOut, Qos, RunIpc, Service};
use cdp_shared::runtime::Reporter;
use cdp_shared::wire::{Control, LabelerMsg, Phase, Query, Status};

use crate::algorithm::Learner;
use crate::profile::Part;

pub(super) struct Ports {
    pub(super) batches: BatchIn,
    pub(super) labels: Inbox<LabelerMsg>,
    /// Every process's status: the actors' CPU use, for the thread choice.
    pub(super) statuses: Inbox<Status>,
    pub(super) policy: PolicyOut,
    pub(super) control: Outbox<Control>,
    pub(super) queries: Outbox<Query>,
    pub(super) report: Reporter,
}

impl Ports {
    /// Open every end on `node`, transitions with `queue_batches` per actor.
    pub(super) fn open(ipc: &RunIpc, node: &Node<Service>, qos: &Qos, queue_batches: usize) -> Result<Self> {
        Ok(Self {
            batches: ipc.batch_subscriber(node, qos, Some(queue_batches))?,
            labels: ipc.subscribe(node, qos)?,
            statuses: ipc.subscribe(node, qos)?,
            policy: ipc.policy_publisher(&ipc.policy(node, qos)?, qos)?,
            control: ipc.publisher(node, qos)?,
            queries: ipc.publisher(node, qos)?,
            report: Reporter::new(ipc, node, qos, "learner")?,
        })
    }

    /// Publish the acting policy of `phase` as the next `version`.
    pub(super) fn publish(&self, phase: Phase, learner: &mut Learner, version: &mut u64) -> Result<()> {
        let start = Instant::now();
        let (shape, weights) = learner.policy_weights(phase);
        *version += 1;
        let header = shape.header(phase, *version, &weights)?;
        self.policy.send(header, &weights).context("publishing policy weights")?;
        learner.add_time(Part::Publish, start.elapsed().as_secs_f64());
        Ok(())
    }
}
