//! `lab.toml`.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Serialize;
use trackbus_support::Lab;
use trackbus_support::lab::marg::Transport;
use trackbus_support::lab::{
    DeviceConfig, DriverKind, FusionSection, LabSection, OutputsSection, RestartSection,
    TargetConfig,
};

/// The lab as a document again, to write it back.
#[derive(Serialize)]
struct Doc<'a> {
    lab: &'a LabSection,
    fusion: &'a FusionSection,
    restart: &'a RestartSection,
    devices: BTreeMap<&'a str, &'a DeviceConfig>,
    targets: BTreeMap<&'a str, &'a TargetConfig>,
    outputs: &'a OutputsSection,
}

/// Parses `data` as a lab file. For a lab that is accepted, checks: every
/// number in it is finite; every target's device exists; every device's
/// driver accepts its options as the driver itself resolves them (a HID
/// layout decodes a report of its minimum length); the lab written back as
/// TOML parses again to the same lab.
pub fn run(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let path = Path::new("/fuzz/lab.toml");
    let Ok(lab) = Lab::parse(text, Some(path)) else {
        return;
    };

    for d in &lab.devices {
        if let Some(p) = d.period_nanos() {
            assert!(p > 0, "device {} has period 0", d.id.as_str());
        }
        let c = &d.config;
        match c.kind() {
            DriverKind::Sim => assert_eq!(c.sim_options().problems(), Vec::<String>::new()),
            DriverKind::Fastrak => {
                if let Err(e) = trackbus_fastrak::resolve_options(Some(d), None, None) {
                    panic!("a validated fastrak device is refused by its driver: {e}");
                }
            }
            DriverKind::Marg => {
                let o =
                    trackbus_marg::resolve_options(Some(d), &trackbus_marg::Overrides::default())
                        .unwrap_or_else(|e| {
                            panic!("a validated marg device is refused by its driver: {e}")
                        });
                if let (Transport::Hid, Some(h)) = (o.transport, &o.hid) {
                    let dec = trackbus_marg::report::ReportDecoder::new(h);
                    let mut report = vec![0u8; dec.min_len().max(1)];
                    if let Some(id) = h.report_id {
                        report[0] = id;
                    }
                    if let Err(e) = dec.decode(&report) {
                        panic!(
                            "a validated HID layout refuses a report of its minimum length: {e}"
                        );
                    }
                }
            }
            DriverKind::Vrpn => {
                let o = c
                    .vrpn
                    .as_ref()
                    .expect("a validated vrpn device has options");
                if let Err(e) = trackbus_vrpn::ClientConfig::from_options(o.get_ref()) {
                    panic!("a validated vrpn device is refused by its driver: {e}");
                }
            }
            DriverKind::Lighthouse => {
                let o = c
                    .lighthouse
                    .as_ref()
                    .expect("a validated lighthouse device has options");
                assert_eq!(o.get_ref().problems(), Vec::<String>::new());
            }
            DriverKind::Blob => assert_eq!(c.blob_options().problems(), Vec::<String>::new()),
            DriverKind::Exec => assert!(c.command.is_some()),
        }
    }
    for t in &lab.targets {
        assert!(
            lab.device(t.device.as_str()).is_some(),
            "target {} uses a device not in the lab",
            t.name.as_str()
        );
    }

    let doc = Doc {
        lab: &lab.lab,
        fusion: &lab.fusion,
        restart: &lab.restart,
        devices: lab
            .devices
            .iter()
            .map(|d| (d.id.as_str(), &d.config))
            .collect(),
        targets: lab
            .targets
            .iter()
            .map(|t| (t.name.as_str(), &t.config))
            .collect(),
        outputs: &lab.outputs,
    };
    let value = toml::Value::try_from(&doc).expect("a parsed lab serialises");
    finite(&value, &mut String::new());
    let again = toml::to_string(&doc).expect("a parsed lab serialises");
    let back = Lab::parse(&again, Some(path))
        .unwrap_or_else(|e| panic!("a lab written back is refused: {e:#?}\n{again}"));
    assert_eq!(
        (&back.lab, &back.fusion, &back.restart),
        (&lab.lab, &lab.fusion, &lab.restart)
    );
    assert_eq!(back.devices, lab.devices, "written back:\n{again}");
    assert_eq!(back.targets, lab.targets, "written back:\n{again}");
    assert_eq!(back.outputs, lab.outputs, "written back:\n{again}");
}

/// Every float in `v` is finite.
fn finite(v: &toml::Value, at: &mut String) {
    match v {
        toml::Value::Float(f) => assert!(f.is_finite(), "{at} = {f} was accepted"),
        toml::Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                let len = at.len();
                at.push_str(&format!("[{i}]"));
                finite(x, at);
                at.truncate(len);
            }
        }
        toml::Value::Table(t) => {
            for (k, x) in t {
                let len = at.len();
                at.push('.');
                at.push_str(k);
                finite(x, at);
                at.truncate(len);
            }
        }
        _ => {}
    }
}
