//! The results of the steps, what they save, and saving: the registration
//! file is updated, never rewritten from scratch (other systems and targets
//! stay), written atomically, the previous file kept as `.bak`; then the
//! running fusion service is watched until it has picked the file up.

use std::path::PathBuf;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use anyhow::Context;
use nalgebra::{Isometry3, Similarity3};
use trackbus_client::{Bus, StatusReader};
use trackbus_registration::file::{Quality, backup_path};
use trackbus_registration::solve::{
    Capture, Eyes, PointFitOptions, PointPair, PoseFitOptions, PosePair, basic_registration, eyes,
    fit_points, fit_poses, head_pose, mount_offset, register_sample,
};
use trackbus_registration::{Registration, SystemRegistration, TargetRegistration};
use trackbus_schema::now_nanos;

use super::readout;
use super::setup::{Glasses, Setup, Subject};

/// The basic step's result.
#[derive(Debug, Clone)]
pub struct BasicResult {
    /// Which sensor, which system.
    pub subject: Subject,
    /// `C`, averaged.
    pub capture: Capture,
    /// `M = K · C⁻¹`.
    pub m: Isometry3<f64>,
    /// When.
    pub captured_at: String,
}

/// The glasses step's result.
#[derive(Debug, Clone)]
pub struct GlassesResult {
    /// Which glasses.
    pub glasses: Glasses,
    /// The unregistered glasses sample, averaged.
    pub capture: Capture,
    /// `O = D⁻¹ · K` with `D = M · C` and the `M` in use at the capture.
    pub o: Isometry3<f64>,
    /// When.
    pub captured_at: String,
}

/// The multi-point step's result.
#[derive(Debug, Clone)]
pub struct MultiResult {
    /// Which sensor, which system.
    pub subject: Subject,
    /// The fitted `M`.
    pub m: Isometry3<f64>,
    /// Residual per point: (point index, metres, degrees when fitted with orientations).
    pub residuals: Vec<(usize, f64, Option<f64>)>,
    /// What goes in the file.
    pub quality: Quality,
    /// Warnings of the fit.
    pub warnings: Vec<String>,
    /// When.
    pub captured_at: String,
}

/// What the run has produced so far.
#[derive(Debug, Clone, Default)]
pub struct Pending {
    /// Basic step.
    pub basic: Option<BasicResult>,
    /// Glasses step.
    pub glasses: Option<GlassesResult>,
    /// Multi-point step (replaces the basic step's `M` of its system).
    pub multi: Option<MultiResult>,
    /// Interocular distance, metres, when set in this run.
    pub interocular_m: Option<f64>,
}

impl Pending {
    /// True when there is anything to save.
    pub fn any(&self) -> bool {
        self.basic.is_some()
            || self.glasses.is_some()
            || self.multi.is_some()
            || self.interocular_m.is_some()
    }

    /// The `M` of `system` this run would save, if it has one.
    pub fn m_of(&self, system: &str) -> Option<Isometry3<f64>> {
        if let Some(m) = self.multi.as_ref().filter(|m| m.subject.system == system) {
            return Some(m.m);
        }
        self.basic
            .as_ref()
            .filter(|b| b.subject.system == system)
            .map(|b| b.m)
    }

    /// The `M` of `system` in force for a new capture: this run's, else the file's.
    pub fn m_in_force(&self, setup: &Setup, system: &str) -> Option<Isometry3<f64>> {
        self.m_of(system).or_else(|| setup.current_m(system))
    }
}

/// Now, RFC 3339, UTC, seconds.
#[allow(clippy::disallowed_methods)]
pub fn now_rfc3339() -> String {
    // Wall-clock time for people reading the file ("captured when?"), not
    // a stamp on the bus: those are CLOCK_MONOTONIC.
    rfc3339(SystemTime::now())
}

/// `t` as RFC 3339, UTC, seconds (humantime's formatter; a time before
/// 1970 reads as the epoch).
pub fn rfc3339(t: SystemTime) -> String {
    let t = if t < UNIX_EPOCH { UNIX_EPOCH } else { t };
    humantime::format_rfc3339_seconds(t).to_string()
}

/// The basic step: `M = K · C⁻¹`.
pub fn solve_basic(
    setup: &Setup,
    subject: &Subject,
    capture: Capture,
) -> anyhow::Result<BasicResult> {
    let m = basic_registration(&setup.k_sensor(), &capture.pose)
        .context("the basic registration failed")?;
    Ok(BasicResult {
        subject: subject.clone(),
        capture,
        m,
        captured_at: now_rfc3339(),
    })
}

/// The glasses step: `D = M · C`, `O = D⁻¹ · K` (eq. 9 / 21).
pub fn solve_glasses(
    setup: &Setup,
    glasses: &Glasses,
    m: &Isometry3<f64>,
    capture: Capture,
) -> anyhow::Result<GlassesResult> {
    let d = register_sample(m, &capture.pose);
    let o = mount_offset(&d, &setup.k_eyes()).context("the glasses registration failed")?;
    Ok(GlassesResult {
        glasses: glasses.clone(),
        capture,
        o,
        captured_at: now_rfc3339(),
    })
}

/// The eyes at the glasses capture, display coordinates.
pub fn eyes_at_capture(g: &GlassesResult, m: &Isometry3<f64>, interocular_m: f64) -> Option<Eyes> {
    let h = head_pose(&register_sample(m, &g.capture.pose), &g.o);
    eyes(&h, interocular_m).ok()
}

/// The multi-point fit of captures at `setup.points` (`(point index, capture)`).
pub fn solve_multi(
    setup: &Setup,
    subject: &Subject,
    captures: &[(usize, Capture)],
) -> anyhow::Result<MultiResult> {
    let (m, residuals, quality, warnings) = if setup.positions_only {
        let pairs: Vec<PointPair> = captures
            .iter()
            .map(|(i, c)| PointPair {
                in_tracker_m: nalgebra::Point3::from(c.pose.translation.vector),
                in_display_m: nalgebra::Point3::from(setup.k_point(*i).translation.vector),
            })
            .collect();
        let fit = fit_points(&pairs, &PointFitOptions::default())
            .context("the multi-point fit failed")?;
        let residuals = captures
            .iter()
            .zip(&fit.residuals_m)
            .map(|((i, _), r)| (*i, *r, None))
            .collect();
        let warnings = fit.warnings.iter().map(ToString::to_string).collect();
        (
            fit.display_from_tracker.isometry,
            residuals,
            fit.quality(),
            warnings,
        )
    } else {
        let pairs: Vec<PosePair> = captures
            .iter()
            .map(|(i, c)| PosePair {
                tracker_from_sensor: c.pose,
                display_from_sensor: setup.k_point(*i),
            })
            .collect();
        let fit =
            fit_poses(&pairs, &PoseFitOptions::default()).context("the multi-point fit failed")?;
        let residuals = captures
            .iter()
            .zip(fit.residuals_m.iter().zip(&fit.residuals_deg))
            .map(|((i, _), (r, d))| (*i, *r, Some(*d)))
            .collect();
        let warnings = fit.warnings.iter().map(ToString::to_string).collect();
        (fit.display_from_tracker, residuals, fit.quality(), warnings)
    };
    let mut quality = quality;
    // The steadiness of the worst capture.
    quality.samples = Some(captures.iter().map(|(_, c)| c.samples as u32).sum());
    quality.motion_m = captures.iter().map(|(_, c)| c.motion_m).reduce(f64::max);
    quality.motion_deg = captures.iter().map(|(_, c)| c.motion_deg).reduce(f64::max);
    Ok(MultiResult {
        subject: subject.clone(),
        m,
        residuals,
        quality,
        warnings,
        captured_at: now_rfc3339(),
    })
}

/// The file after this run: the current one (or an empty one) with this
/// run's results applied. The glasses' offset is computed with the final
/// `M` of their system.
pub fn build(setup: &Setup, pending: &Pending) -> anyhow::Result<Registration> {
    let mut reg = setup.current.clone().unwrap_or_default();
    if let Some(b) = &pending.basic {
        let mut s = SystemRegistration::new(Similarity3::from_isometry(b.m, 1.0));
        s.method = Some("averaged".into());
        s.captured = Some(b.captured_at.clone());
        s.devices = vec![b.subject.source.to_string()];
        s.quality = b.capture.quality();
        reg.systems.insert(b.subject.system.clone(), s);
    }
    if let Some(mr) = &pending.multi {
        let mut s = SystemRegistration::new(Similarity3::from_isometry(mr.m, 1.0));
        s.method = Some("multi-point".into());
        s.captured = Some(mr.captured_at.clone());
        s.devices = vec![mr.subject.source.to_string()];
        s.quality = mr.quality.clone();
        reg.systems.insert(mr.subject.system.clone(), s);
    }
    if let Some(g) = &pending.glasses {
        let system = &g.glasses.subject.system;
        let m = pending.m_in_force(setup, system).with_context(|| {
            format!("the glasses need the registration of tracking system {system:?}: do the basic step first")
        })?;
        let d = register_sample(&m, &g.capture.pose);
        let o = mount_offset(&d, &setup.k_eyes()).context("the glasses registration failed")?;
        let mut t = TargetRegistration::new(o);
        t.method = Some("glasses".into());
        t.captured = Some(g.captured_at.clone());
        t.devices = vec![g.glasses.subject.source.to_string()];
        t.quality = g.capture.quality();
        reg.targets.insert(g.glasses.target.clone(), t);
    }
    if let Some(d) = pending.interocular_m {
        reg.interocular_m = d;
    }
    reg.created = Some(now_rfc3339());
    // What is about to be written must read back: the same checks the
    // fusion service applies.
    Registration::parse(&reg.to_toml(), &setup.path)
        .context("the new registration does not pass validation; nothing was saved")?;
    Ok(reg)
}

/// What will change in the file, line by line, in words.
pub fn describe_changes(setup: &Setup, pending: &Pending) -> Vec<String> {
    let mut out = Vec::new();
    let at = setup.k_sensor().translation.vector;
    let mut system_line = |system: &str, method: &str, m: &Isometry3<f64>, quality: String| {
        let diff = setup
            .current_m(system)
            .map(|old| {
                let (d, r) = readout::difference(&old, m, &at);
                format!("; moves the known point by {:.1} mm and turns by {:.2}° against the current file", d * 1e3, r)
            })
            .unwrap_or_else(|| "; new in the file".into());
        out.push(format!("system {system}: {method}, {quality}{diff}"));
    };
    if let Some(b) = &pending.basic
        && pending
            .multi
            .as_ref()
            .is_none_or(|m| m.subject.system != b.subject.system)
    {
        system_line(
            &b.subject.system,
            "basic registration",
            &b.m,
            format!(
                "capture RMS {:.2} mm / {:.2}°",
                b.capture.std_m * 1e3,
                b.capture.std_deg
            ),
        );
    }
    if let Some(m) = &pending.multi {
        system_line(
            &m.subject.system,
            &format!("multi-point ({} points)", m.residuals.len()),
            &m.m,
            format!(
                "residuals RMS {:.2} mm, largest {:.2} mm",
                m.quality.residual_rms_m.unwrap_or(0.0) * 1e3,
                m.quality.residual_max_m.unwrap_or(0.0) * 1e3
            ),
        );
    }
    if let Some(g) = &pending.glasses {
        let o = g.o.translation.vector;
        out.push(format!(
            "target {}: glasses mount offset, the mid-eye point {:.1} cm from the sensor, capture RMS {:.2} mm / {:.2}°",
            g.glasses.target,
            o.norm() * 100.0,
            g.capture.std_m * 1e3,
            g.capture.std_deg
        ));
    }
    if let Some(d) = pending.interocular_m {
        out.push(format!("interocular distance: {:.1} mm", d * 1e3));
    }
    if let Some(g) = &setup.glasses
        && pending.glasses.is_none()
        && pending.m_of(&g.subject.system).is_some()
        && setup.current_o(&g.target).is_some()
    {
        out.push(format!(
            "note: the offset of target {} in the file was measured through the old registration of {}; \
             register the glasses again (step 2, or --capture glasses) so the eyes stay right",
            g.target, g.subject.system
        ));
    }
    out
}

/// What saving did.
#[derive(Debug, Clone)]
pub struct Saved {
    /// The file written.
    pub path: PathBuf,
    /// Where the previous file is kept, if there was one.
    pub backup: Option<PathBuf>,
    /// When.
    pub at: String,
}

/// Writes `reg` atomically (temporary file, fsync, rename), keeping the
/// previous file as `<file>.bak`.
pub fn save(setup: &Setup, reg: &Registration) -> anyhow::Result<Saved> {
    let existed = setup.path.exists();
    if let Some(dir) = setup.path.parent().filter(|d| !d.as_os_str().is_empty())
        && !dir.exists()
    {
        anyhow::bail!(
            "cannot save {}: the directory {} does not exist",
            setup.path.display(),
            dir.display()
        );
    }
    reg.save_atomic(&setup.path).with_context(|| {
        format!(
            "cannot save {}; nothing changed on disk",
            setup.path.display()
        )
    })?;
    Ok(Saved {
        path: setup.path.clone(),
        backup: existed.then(|| backup_path(&setup.path)),
        at: reg.created.clone().unwrap_or_default(),
    })
}

/// The fusion service's registration counters, to see it reload.
#[derive(Debug)]
pub struct FusionWatch {
    reader: Option<StatusReader>,
    before: Option<(u64, u64)>,
}

/// What the fusion service did with a saved file.
#[derive(Debug, Clone, PartialEq)]
pub enum FusionOutcome {
    /// Loaded: the generation now in force.
    Loaded(u64),
    /// Refused it (it logs why).
    Refused,
    /// No word within the wait (not running, or reading another file).
    Unknown,
}

impl FusionWatch {
    /// Notes the counters before saving.
    pub fn before_save(bus: &Bus) -> Self {
        let mut reader = bus.status().ok();
        let before = reader
            .as_mut()
            .and_then(|r| r.latest(Duration::from_millis(600)))
            .map(|s| (s.registration_generation, s.registration_refused));
        Self { reader, before }
    }

    /// Without waiting: whether the fusion service has loaded or refused
    /// the file since [`FusionWatch::before_save`]; `None` while it has not.
    pub fn poll(&mut self) -> Option<FusionOutcome> {
        let (reader, (gen0, refused0)) = (self.reader.as_mut()?, self.before?);
        let s = reader.try_latest()?;
        if s.registration_generation > gen0 {
            Some(FusionOutcome::Loaded(s.registration_generation))
        } else if s.registration_refused > refused0 {
            Some(FusionOutcome::Refused)
        } else {
            None
        }
    }

    /// True when there is a fusion service to watch.
    pub fn watching(&self) -> bool {
        self.reader.is_some() && self.before.is_some()
    }

    /// Waits up to `timeout` for the fusion service to load or refuse the file.
    pub fn after_save(&mut self, timeout: Duration) -> FusionOutcome {
        let (Some(reader), Some((gen0, refused0))) = (self.reader.as_mut(), self.before) else {
            return FusionOutcome::Unknown;
        };
        let deadline = now_nanos() + timeout.as_nanos() as u64;
        while now_nanos() < deadline {
            if let Some(s) = reader.latest(Duration::from_millis(100)) {
                if s.registration_generation > gen0 {
                    return FusionOutcome::Loaded(s.registration_generation);
                }
                if s.registration_refused > refused0 {
                    return FusionOutcome::Refused;
                }
            }
        }
        FusionOutcome::Unknown
    }
}

impl FusionOutcome {
    /// In words.
    pub fn describe(&self, setup: &Setup) -> String {
        match self {
            Self::Loaded(g) => format!(
                "the fusion service loaded it (registration generation {g}): renderers see the new poses now"
            ),
            Self::Refused => format!(
                "the fusion service REFUSED it and keeps the registration it had; see its log, and check {}",
                setup.path.display()
            ),
            Self::Unknown => format!(
                "the fusion service did not report loading it; is it running, and is {} its lab's registration file?",
                setup.path.display()
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rfc3339_dates() {
        assert_eq!(rfc3339(UNIX_EPOCH), "1970-01-01T00:00:00Z");
        let t = UNIX_EPOCH + Duration::from_secs(951_782_400 + 3_661);
        assert_eq!(rfc3339(t), "2000-02-29T01:01:01Z");
        let t = UNIX_EPOCH + Duration::from_secs(1_735_689_599);
        assert_eq!(rfc3339(t), "2024-12-31T23:59:59Z");
    }
}
