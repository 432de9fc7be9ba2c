//! Photon feedback: a renderer says, per frame, which pose it used and when
//! the frame is expected on (or was put on) the display. The reports go on
//! `<bus>/v1/frames/<renderer>`, a queue of this renderer's own, which
//! `trackbus latency` reads to show sample → read → photons. Reporting is
//! wait-free and makes no system call: a loan and a send into shared memory,
//! with no wake-up (the latency tool polls).

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::CallbackProgression;
use iceoryx2::service::Service;
use trackbus_schema::{
    FRAME_PHOTON_MEASURED, FRAME_PREDICTED, FrameReport, Name, PoseHeader, explain,
};

use crate::predict::Predicted;
use crate::{Bus, ClientError, PoseReading};

/// Reports a renderer keeps before the oldest is overwritten: about 11 s at
/// 90 Hz for a reader that is not keeping up.
pub const FRAME_QUEUE: usize = 1024;
/// Readers of one renderer's reports (latency tool, recorder, ...).
const FRAME_READERS: usize = 4;

/// A renderer's frame reports. One per renderer process and thread.
pub struct FrameReporter<S: Service> {
    publisher: Publisher<S, FrameReport, ()>,
    renderer: Name,
    frame: u64,
}

impl<S: Service> std::fmt::Debug for FrameReporter<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FrameReporter")
            .field("renderer", &self.renderer)
            .field("frame", &self.frame)
            .finish()
    }
}

impl<S: Service> Bus<S> {
    /// A reporter of this renderer's frames, named `renderer` (a name like a
    /// target's: letters, digits, `_`, `-`). A renderer restarted under the
    /// same name continues the same queue.
    pub fn frame_reporter(&self, renderer: &str) -> Result<FrameReporter<S>, ClientError> {
        let renderer = Name::new(renderer).map_err(ClientError::TargetName)?;
        let name = self
            .name
            .frames_service(&renderer)
            .map_err(ClientError::TargetName)?;
        let service = self
            .node
            .service_builder(&name)
            .publish_subscribe::<FrameReport>()
            .max_publishers(2)
            .max_subscribers(FRAME_READERS)
            .subscriber_max_buffer_size(FRAME_QUEUE)
            .history_size(0)
            .enable_safe_overflow(true)
            .max_nodes(FRAME_READERS + 4)
            .open_or_create()
            .map_err(|e| ClientError::Open {
                service: name.to_string(),
                hint: explain::pubsub_open_or_create(e),
                source: e.into(),
            })?;
        let publisher = service
            .publisher_builder()
            .max_loaned_samples(1)
            .create()
            .map_err(|e| ClientError::Port {
                service: name.to_string(),
                source: e.into(),
            })?;
        Ok(FrameReporter {
            publisher,
            renderer,
            frame: 0,
        })
    }
}

/// Reads one renderer's frame reports (for `trackbus latency`, recorders).
pub struct FrameReader<S: Service> {
    subscriber: Subscriber<S, FrameReport, ()>,
}

impl<S: Service> std::fmt::Debug for FrameReader<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FrameReader").finish_non_exhaustive()
    }
}

impl<S: Service> FrameReader<S> {
    /// The next report not read yet, oldest first.
    pub fn try_next(&mut self) -> Option<FrameReport> {
        match self.subscriber.receive() {
            Ok(Some(s)) => Some(*s.payload()),
            _ => None,
        }
    }
}

impl<S: Service> Bus<S> {
    /// The renderers that report frames on this bus (or did, while their
    /// queue lives).
    pub fn frame_renderers(&self) -> Vec<String> {
        let prefix = self.name.frames_prefix();
        let mut out = Vec::new();
        let _ = S::list(self.node.config(), |details| {
            if let Some(r) = details.static_details.name().as_str().strip_prefix(&prefix) {
                out.push(r.to_owned());
            }
            CallbackProgression::Continue
        });
        out.sort();
        out.dedup();
        out
    }

    /// A reader of renderer `renderer`'s frame reports, from now on.
    pub fn frame_reader(&self, renderer: &str) -> Result<FrameReader<S>, ClientError> {
        let renderer = Name::new(renderer).map_err(ClientError::TargetName)?;
        let name = self
            .name
            .frames_service(&renderer)
            .map_err(ClientError::TargetName)?;
        let service = self
            .node
            .service_builder(&name)
            .publish_subscribe::<FrameReport>()
            .open()
            .map_err(|e| ClientError::Open {
                service: name.to_string(),
                hint: explain::pubsub_open(e),
                source: e.into(),
            })?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(FRAME_QUEUE)
            .create()
            .map_err(|e| ClientError::Port {
                service: name.to_string(),
                source: e.into(),
            })?;
        Ok(FrameReader { subscriber })
    }
}

impl<S: Service> FrameReporter<S> {
    /// This frame used `reading`; its photons are expected at (`measured =
    /// false`) or were seen at (`measured = true`) monotonic time
    /// `t_photon_nanos`.
    pub fn report(
        &mut self,
        reading: &PoseReading,
        t_photon_nanos: u64,
        measured: bool,
    ) -> Result<(), ClientError> {
        self.send(
            &reading.header,
            reading.pose.target,
            reading.t_read_nanos,
            t_photon_nanos,
            0,
            measured,
        )
    }

    /// This frame used the predicted pose `p`.
    pub fn report_predicted(
        &mut self,
        p: &Predicted,
        t_photon_nanos: u64,
        measured: bool,
    ) -> Result<(), ClientError> {
        self.send(
            &p.header,
            p.pose.target,
            p.t_read_nanos,
            t_photon_nanos,
            p.horizon_nanos,
            measured,
        )
    }

    /// Frames reported so far.
    pub fn frames(&self) -> u64 {
        self.frame
    }

    fn send(
        &mut self,
        header: &PoseHeader,
        target: Name,
        t_read_nanos: u64,
        t_photon_nanos: u64,
        predicted_horizon_nanos: i64,
        measured: bool,
    ) -> Result<(), ClientError> {
        let mut flags = 0;
        if measured {
            flags |= FRAME_PHOTON_MEASURED;
        }
        if predicted_horizon_nanos != 0 {
            flags |= FRAME_PREDICTED;
        }
        let report = FrameReport {
            renderer: self.renderer,
            target,
            frame: self.frame,
            fusion_session: header.fusion_session,
            pose_seq: header.seq,
            t_sample_nanos: header.t_sample_nanos,
            t_fusion_out_nanos: header.t_fusion_out_nanos,
            t_read_nanos,
            t_photon_nanos,
            predicted_horizon_nanos,
            flags,
            reserved: 0,
        };
        let port = |e: crate::Cause| ClientError::Port {
            service: format!("frames/{}", self.renderer),
            source: e,
        };
        let chunk = self.publisher.loan_uninit().map_err(|e| port(e.into()))?;
        chunk
            .write_payload(report)
            .send()
            .map_err(|e| port(e.into()))?;
        self.frame += 1;
        Ok(())
    }
}
