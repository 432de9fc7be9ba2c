//! What a registration run works on: the lab, the bus, the registration
//! file, which sensor is held for which step, the known points, limits.

use std::path::PathBuf;

use anyhow::Context;
use nalgebra::{Isometry3, Vector3};
use trackbus_registration::Registration;
use trackbus_registration::solve::{CaptureLimits, KnownPoint};
use trackbus_schema::{BusName, Name};
use trackbus_support::Lab;

use super::capture::{Source, Timing};
use super::{RegisterArgs, Step};

/// What the run is for (defaults differ).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// The interactive wizard.
    Wizard,
    /// `--capture STEP`.
    Batch(Step),
    /// `--verify`.
    Verify,
}

/// A sensor and the tracking system whose registration applies to it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Subject {
    /// The device's sensor.
    pub source: Source,
    /// The tracking system (`[systems.<name>]` in the file).
    pub system: String,
}

/// The glasses: a target of the lab and the sensor on them.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Glasses {
    /// `[targets.<name>]` in the file.
    pub target: String,
    /// The sensor on the glasses and its system.
    pub subject: Subject,
    /// Whether the lab marks it `glasses = true`.
    pub is_glasses: bool,
}

/// Everything a run needs to know before it starts.
#[derive(Debug, Clone)]
pub struct Setup {
    /// The bus.
    pub bus: BusName,
    /// The lab, when `--config` was given.
    pub lab: Option<Lab>,
    /// The registration file.
    pub path: PathBuf,
    /// What the file holds now, when it is readable and valid.
    pub current: Option<Registration>,
    /// Why the file could not be used, when it exists but is broken.
    pub current_problem: Option<String>,
    /// The sensor held for the basic step, multi-point and verify.
    pub basic: Option<Subject>,
    /// The glasses.
    pub glasses: Option<Glasses>,
    /// Where the sensor is held: `K` for the basic step.
    pub known: KnownPoint,
    /// Where the mid-eye point is held: `K` for the glasses step.
    pub known_eyes: KnownPoint,
    /// The multi-point mode's points (the ruler's end), display coordinates.
    pub points: Vec<Vector3<f64>>,
    /// Fit the multi-point registration to positions only.
    pub positions_only: bool,
    /// Capture window and motion limits.
    pub limits: CaptureLimits,
    /// How captures start.
    pub timing: Timing,
    /// Ring the bell.
    pub beep: bool,
    /// `--interocular`, metres.
    pub interocular_m: Option<f64>,
    /// Notes for the user found while resolving (shown once).
    pub notes: Vec<String>,
}

fn name(id: &str, what: &str) -> anyhow::Result<Name> {
    Name::new(id).with_context(|| format!("{what} {id:?} is not a valid id"))
}

impl Setup {
    /// Resolves the options against the lab file.
    pub fn resolve(args: &RegisterArgs, mode: Mode) -> anyhow::Result<Self> {
        let lab = match &args.config {
            Some(p) => Some(Lab::load(p).with_context(|| format!("cannot use {}", p.display()))?),
            None => None,
        };
        let bus = args.bus.resolve(lab.as_ref()).context("invalid bus name")?;
        let path = match (&args.registration, &lab) {
            (Some(p), _) => p.clone(),
            (None, Some(l)) => l.registration_path(),
            (None, None) => PathBuf::from("registration.toml"),
        };
        let (current, current_problem) = if path.exists() {
            match Registration::load(&path) {
                Ok(r) => (Some(r), None),
                Err(e) => {
                    let source = std::error::Error::source(&e)
                        .map(|s| format!(": {s}"))
                        .unwrap_or_default();
                    (None, Some(format!("{e}{source}")))
                }
            }
        } else {
            (None, None)
        };
        let mut notes = Vec::new();
        let system_of = |device: &Name| -> String {
            if let Some(s) = &args.system {
                return s.clone();
            }
            lab.as_ref()
                .and_then(|l| l.device(device.as_str()))
                .map(|d| d.config.system_or(device.as_str()).to_owned())
                .unwrap_or_else(|| device.to_string())
        };
        if let (Some(l), Some(d)) = (&lab, &args.device)
            && l.device(d).is_none()
        {
            anyhow::bail!(
                "device {d:?} is not in {} (devices there: {})",
                l.path
                    .as_deref()
                    .unwrap_or(std::path::Path::new("the lab"))
                    .display(),
                l.devices
                    .iter()
                    .map(|d| d.id.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }

        // The glasses.
        let batch_glasses = mode == Mode::Batch(Step::Glasses);
        let glasses = match &lab {
            Some(l) => {
                let target = match &args.target {
                    Some(t) => Some(
                        l.targets
                            .iter()
                            .find(|x| x.name.as_str() == t)
                            .with_context(|| {
                                format!(
                                    "target {t:?} is not in the lab (targets there: {})",
                                    l.targets
                                        .iter()
                                        .map(|x| x.name.as_str())
                                        .collect::<Vec<_>>()
                                        .join(", ")
                                )
                            })?,
                    ),
                    None => {
                        let all: Vec<_> = l.targets.iter().filter(|t| t.config.glasses).collect();
                        let matching: Vec<_> = all
                            .iter()
                            .filter(|t| {
                                !batch_glasses
                                    || (args
                                        .device
                                        .as_deref()
                                        .is_none_or(|d| t.device.as_str() == d)
                                        && args.sensor.is_none_or(|s| t.config.sensor == s))
                            })
                            .copied()
                            .collect();
                        if batch_glasses && matching.len() > 1 {
                            anyhow::bail!(
                                "the lab has several glasses targets ({}); choose one with --target",
                                matching
                                    .iter()
                                    .map(|t| t.name.as_str())
                                    .collect::<Vec<_>>()
                                    .join(", ")
                            );
                        }
                        matching.first().copied()
                    }
                };
                match target {
                    Some(t) => {
                        let mut source = Source {
                            device: t.device,
                            sensor: t.config.sensor,
                        };
                        if batch_glasses {
                            if let Some(d) = &args.device {
                                source.device = name(d, "device")?;
                            }
                            if let Some(s) = args.sensor {
                                source.sensor = s;
                            }
                        }
                        if !t.config.glasses {
                            notes.push(format!(
                                "target {} is not marked `glasses = true` in the lab: its offset is \
                                 saved, but readers get no eye positions for it",
                                t.name
                            ));
                        }
                        Some(Glasses {
                            target: t.name.to_string(),
                            subject: Subject {
                                system: system_of(&source.device),
                                source,
                            },
                            is_glasses: t.config.glasses,
                        })
                    }
                    None => None,
                }
            }
            None => {
                let target = match (&args.target, mode) {
                    (Some(t), _) => Some(t.clone()),
                    (None, Mode::Wizard) => Some("head".to_owned()),
                    (None, _) => None,
                };
                match (target, &args.device) {
                    (Some(target), Some(d)) => {
                        let device = name(d, "device")?;
                        let sensor = if batch_glasses {
                            args.sensor.unwrap_or(0)
                        } else {
                            args.glasses_sensor.or(args.sensor).unwrap_or(0)
                        };
                        Some(Glasses {
                            target,
                            subject: Subject {
                                system: system_of(&device),
                                source: Source { device, sensor },
                            },
                            is_glasses: true,
                        })
                    }
                    _ => None,
                }
            }
        };

        // The sensor held for the basic step.
        let basic = match (&args.device, &lab) {
            (Some(d), _) => {
                let device = name(d, "device")?;
                let sensor = args.sensor.unwrap_or_else(|| {
                    lab.as_ref()
                        .and_then(|l| {
                            l.targets
                                .iter()
                                .find(|t| t.device == device && !t.config.glasses)
                                .map(|t| t.config.sensor)
                        })
                        .unwrap_or(0)
                });
                Some(Source { device, sensor })
            }
            (None, Some(l)) => {
                let glasses_system = glasses.as_ref().map(|g| g.subject.system.clone());
                let free = l.targets.iter().find(|t| {
                    !t.config.glasses
                        && glasses_system
                            .as_deref()
                            .is_none_or(|s| system_of(&t.device) == s)
                });
                match (free, &glasses) {
                    (Some(t), _) => Some(Source {
                        device: t.device,
                        sensor: args.sensor.unwrap_or(t.config.sensor),
                    }),
                    (None, Some(g)) => Some(Source {
                        sensor: args.sensor.unwrap_or(g.subject.source.sensor),
                        ..g.subject.source
                    }),
                    (None, None) => l.devices.first().map(|d| Source {
                        device: d.id,
                        sensor: args.sensor.unwrap_or(0),
                    }),
                }
            }
            (None, None) => None,
        }
        .map(|source| Subject {
            system: system_of(&source.device),
            source,
        });
        let needs_basic = matches!(
            mode,
            Mode::Wizard | Mode::Verify | Mode::Batch(Step::Basic) | Mode::Batch(Step::MultiPoint)
        );
        if needs_basic && basic.is_none() && !(mode == Mode::Verify && args.target.is_some()) {
            anyhow::bail!(
                "which sensor? give --device ID (and --sensor N), or --config LAB.TOML to take them from the lab"
            );
        }
        if batch_glasses && glasses.is_none() {
            anyhow::bail!(match &lab {
                Some(_) =>
                    "the lab has no glasses target (a target with `glasses = true`); name one with --target",
                None =>
                    "without a lab file, --capture glasses needs --target NAME and --device ID (and --sensor N)",
            });
        }

        let point = args
            .known_point
            .unwrap_or_else(|| KnownPoint::default().point_in_display_m);
        let edge = args.edge_offset.metres;
        let known = KnownPoint::at(point).with_edge_to_origin_m(edge);
        let known_eyes = KnownPoint::at(point);
        known
            .display_from_sensor()
            .context("the known point is not usable")?;
        let points = if args.points.is_empty() {
            [
                Vector3::zeros(),
                Vector3::new(-0.1, 0.0, 0.0),
                Vector3::new(0.1, 0.0, 0.0),
                Vector3::new(0.0, 0.1, 0.0),
                Vector3::new(0.0, -0.1, 0.0),
            ]
            .iter()
            .map(|d| point + d)
            .collect()
        } else {
            args.points.clone()
        };
        let limits = CaptureLimits {
            window_s: args.window.as_secs_f64(),
            max_motion_m: args.max_motion.metres,
            max_motion_deg: args.max_turn_deg,
            ..CaptureLimits::default()
        };
        if !(limits.window_s > 0.0 && limits.max_motion_m > 0.0 && limits.max_motion_deg > 0.0) {
            anyhow::bail!("--window, --max-motion and --max-turn-deg must be more than zero");
        }
        let batch = matches!(mode, Mode::Batch(_));
        let timing = Timing {
            countdown: args.countdown.unwrap_or(if batch {
                std::time::Duration::ZERO
            } else {
                std::time::Duration::from_secs(3)
            }),
            still_for: args.still_for,
            hands_free: !args.no_hands_free,
        };
        if let Some(i) = args.interocular
            && !(i.metres > 0.0 && i.metres < 0.2)
        {
            anyhow::bail!(
                "--interocular {} m is not a distance between eyes; write e.g. 63mm or 6.3cm",
                i.metres
            );
        }
        Ok(Self {
            bus,
            lab,
            path,
            current,
            current_problem,
            basic,
            glasses,
            known,
            known_eyes,
            points,
            positions_only: args.positions_only,
            limits,
            timing,
            beep: !args.no_beep && !batch,
            interocular_m: args.interocular.map(|l| l.metres),
            notes,
        })
    }

    /// `K` for the basic step.
    pub fn k_sensor(&self) -> Isometry3<f64> {
        self.known
            .display_from_sensor()
            .unwrap_or_else(|_| Isometry3::identity())
    }

    /// `K` for the glasses step.
    pub fn k_eyes(&self) -> Isometry3<f64> {
        self.known_eyes
            .display_from_sensor()
            .unwrap_or_else(|_| Isometry3::identity())
    }

    /// `K` of multi-point point `i`.
    pub fn k_point(&self, i: usize) -> Isometry3<f64> {
        KnownPoint {
            point_in_display_m: self.points[i],
            ..self.known
        }
        .display_from_sensor()
        .unwrap_or_else(|_| Isometry3::identity())
    }

    /// The current `M` of `system` in the file, if any (rigid part).
    pub fn current_m(&self, system: &str) -> Option<Isometry3<f64>> {
        self.current
            .as_ref()
            .and_then(|r| r.systems.get(system))
            .map(|s| s.display_from_tracker.isometry)
    }

    /// The current `M` of `system`, or an error saying to do the basic
    /// step first (`why`: what it is needed for).
    pub fn need_m(&self, system: &str, why: &str) -> anyhow::Result<Isometry3<f64>> {
        self.current_m(system).with_context(|| match &self.current_problem {
            Some(p) => format!(
                "{} cannot be used ({p}); do the basic registration first (--capture basic): {why}",
                self.path.display()
            ),
            None => format!(
                "{} has no registration of tracking system {system:?}; do the basic registration \
                 first (--capture basic): {why}",
                self.path.display()
            ),
        })
    }

    /// The current `O` of `target` in the file, if any.
    pub fn current_o(&self, target: &str) -> Option<Isometry3<f64>> {
        self.current
            .as_ref()
            .and_then(|r| r.targets.get(target))
            .map(|t| t.sensor_from_target)
    }

    /// The lab's name or file, for headers.
    pub fn lab_label(&self) -> String {
        match &self.lab {
            Some(l) => match (&l.lab.name, &l.path) {
                (Some(n), _) => format!("lab {n}"),
                (None, Some(p)) => format!("lab {}", p.display()),
                (None, None) => "lab".into(),
            },
            None => "no lab file".into(),
        }
    }

    /// The point in words: "30.5 cm in front of the screen centre" or
    /// "(x, y, z) cm".
    pub fn describe_point(p: &Vector3<f64>) -> String {
        let cm = |v: f64| format!("{:.1} cm", v * 100.0);
        let z = if p.z >= 0.0 {
            format!("{} in front of the screen", cm(p.z))
        } else {
            format!("{} behind the screen", cm(-p.z))
        };
        let x = (p.x.abs() >= 0.0005).then(|| {
            format!(
                "{} to the {}",
                cm(p.x.abs()),
                if p.x > 0.0 { "right" } else { "left" }
            )
        });
        let y = (p.y.abs() >= 0.0005).then(|| {
            format!(
                "{} {}",
                cm(p.y.abs()),
                if p.y > 0.0 { "above" } else { "below" }
            )
        });
        match (x, y) {
            (None, None) => format!("{z}, at its centre"),
            (Some(x), None) => format!("{z}, {x} of its centre"),
            (None, Some(y)) => format!("{z}, {y} its centre"),
            (Some(x), Some(y)) => format!("{z}, {x} of and {y} its centre"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_in_words() {
        let d = |x, y, z| Setup::describe_point(&Vector3::new(x, y, z));
        assert_eq!(
            d(0.0, 0.0, 0.3048),
            "30.5 cm in front of the screen, at its centre"
        );
        assert_eq!(
            d(-0.1, 0.0, 0.3),
            "30.0 cm in front of the screen, 10.0 cm to the left of its centre"
        );
        assert_eq!(
            d(0.0, 0.1, 0.3),
            "30.0 cm in front of the screen, 10.0 cm above its centre"
        );
        assert_eq!(
            d(0.05, -0.02, 0.3),
            "30.0 cm in front of the screen, 5.0 cm to the right of and 2.0 cm below its centre"
        );
    }
}
