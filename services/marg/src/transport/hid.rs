//! The HID backend: hidapi on Linux hidraw (no C library), opened by
//! vendor/product id (and serial number) or by path. Every read returns
//! one input report, its first byte the report id when the device numbers
//! its reports.

use std::ffi::CString;
use std::io;
use std::path::PathBuf;

use hidapi::{HidApi, HidDevice, HidError};
use trackbus_support::lab::marg::HidOptions;

use super::{Hints, OpenError, Opener, READ_TIMEOUT, Transport, classify};

/// An open HID device.
pub struct HidTransport {
    device: HidDevice,
    path: String,
}

impl std::fmt::Debug for HidTransport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HidTransport")
            .field("path", &self.path)
            .finish()
    }
}

impl HidTransport {
    /// The hidraw path it was opened at.
    pub fn path(&self) -> &str {
        &self.path
    }
}

impl Transport for HidTransport {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let ms = READ_TIMEOUT.as_millis() as i32;
        self.device
            .read_timeout(buf, ms)
            .map_err(|e| io::Error::new(io::ErrorKind::BrokenPipe, hid_message(&e)))
    }
}

fn hid_message(e: &HidError) -> String {
    match e {
        HidError::HidApiError { message } => message.clone(),
        other => other.to_string(),
    }
}

/// Which device to open.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Selector {
    /// By ids, the first match (with this serial number, if given).
    Ids {
        /// Vendor id.
        vid: u16,
        /// Product id.
        pid: u16,
        /// Serial number.
        serial: Option<String>,
    },
    /// By path.
    Path(PathBuf),
}

impl Selector {
    /// The selector of a layout (validated: it has ids or a path).
    pub fn of(h: &HidOptions) -> Selector {
        match (&h.path, h.vid, h.pid) {
            (Some(p), _, _) => Selector::Path(p.clone()),
            (None, Some(vid), Some(pid)) => Selector::Ids {
                vid,
                pid,
                serial: h.serial.clone(),
            },
            _ => Selector::Path(PathBuf::new()),
        }
    }

    fn describe(&self) -> String {
        match self {
            Selector::Ids { vid, pid, serial } => match serial {
                Some(s) => format!("HID device {vid:04x}:{pid:04x} (serial {s:?})"),
                None => format!("HID device {vid:04x}:{pid:04x}"),
            },
            Selector::Path(p) => format!("HID device {}", p.display()),
        }
    }
}

/// Opens a HID device.
#[derive(Debug, Clone)]
pub struct HidOpener {
    selector: Selector,
}

impl HidOpener {
    /// An opener for the device of `h`.
    pub fn new(h: &HidOptions) -> Self {
        Self {
            selector: Selector::of(h),
        }
    }
}

fn hints(sel: &Selector) -> Hints {
    let rule = match sel {
        Selector::Ids { vid, pid, .. } => format!(
            "KERNEL==\"hidraw*\", ATTRS{{idVendor}}==\"{vid:04x}\", ATTRS{{idProduct}}==\"{pid:04x}\", MODE=\"0660\", GROUP=\"plugdev\""
        ),
        Selector::Path(_) => "KERNEL==\"hidraw*\", ATTRS{idVendor}==\"<vid>\", ATTRS{idProduct}==\"<pid>\", MODE=\"0660\", GROUP=\"plugdev\"".into(),
    };
    Hints {
        absent: match sel {
            Selector::Ids { .. } => "is not connected",
            Selector::Path(_) => "does not exist",
        },
        not_found: match sel {
            Selector::Ids { .. } => "plug it in, or check vid and pid with `lsusb` (`ls /dev/hidraw*` lists HID devices)".into(),
            Selector::Path(_) => "check the cable and `hid.path` (`ls /dev/hidraw*` lists HID devices; vid and pid survive re-plugging better)".into(),
        },
        permission: format!(
            "hidraw devices belong to root by default: add a udev rule such as /etc/udev/rules.d/70-trackbus-marg.rules with `{rule}`, add your user to plugdev, then re-plug the device"
        ),
        busy: "another process holds it".into(),
    }
}

/// Maps a hidapi error of an open to an [`OpenError`].
fn open_error(device: String, e: &HidError, h: &Hints) -> OpenError {
    let msg = hid_message(e);
    let kind = if msg.contains("os error 13") || msg.contains("Permission denied") {
        io::ErrorKind::PermissionDenied
    } else if msg.contains("os error 2)")
        || msg.contains("No such file")
        || msg.contains("not found")
    {
        io::ErrorKind::NotFound
    } else if msg.contains("os error 16") || msg.contains("busy") {
        io::ErrorKind::ResourceBusy
    } else if msg.contains("not a HIDRAW device") {
        return OpenError::WrongKind {
            device,
            expected: "a HID device",
            what: "not a hidraw device".into(),
        };
    } else {
        io::ErrorKind::Other
    };
    classify(device, kind, msg, h)
}

impl Opener for HidOpener {
    type Port = HidTransport;

    fn open(&mut self) -> Result<HidTransport, OpenError> {
        let sel = &self.selector;
        let h = hints(sel);
        let device = sel.describe();
        let api = HidApi::new().map_err(|e| OpenError::Other {
            device: device.clone(),
            detail: format!("cannot list HID devices: {}", hid_message(&e)),
        })?;
        let path = match sel {
            Selector::Path(p) => {
                if let Err(e) = std::fs::metadata(p) {
                    return Err(classify(device, e.kind(), e.to_string(), &h));
                }
                p.to_string_lossy().into_owned()
            }
            Selector::Ids { vid, pid, serial } => {
                let found = api.device_list().find(|d| {
                    d.vendor_id() == *vid
                        && d.product_id() == *pid
                        && serial
                            .as_deref()
                            .is_none_or(|s| d.serial_number() == Some(s))
                });
                match found {
                    Some(d) => d.path().to_string_lossy().into_owned(),
                    None => {
                        return Err(classify(device, io::ErrorKind::NotFound, String::new(), &h));
                    }
                }
            }
        };
        let device = format!("{device} at {path}");
        let c = CString::new(path.clone()).map_err(|_| OpenError::Other {
            device: device.clone(),
            detail: "the path contains a NUL byte".into(),
        })?;
        let dev = api
            .open_path(&c)
            .map_err(|e| open_error(device.clone(), &e, &h))?;
        Ok(HidTransport { device: dev, path })
    }

    fn describe(&self) -> String {
        self.selector.describe()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_path_says_which_and_what_to_check() {
        let mut o = HidOpener {
            selector: Selector::Path("/dev/hidraw-nope".into()),
        };
        let e = o.open().unwrap_err();
        assert!(e.is_absent());
        let t = e.to_string();
        assert!(t.contains("/dev/hidraw-nope does not exist"), "{t}");
    }

    #[test]
    fn absent_ids_say_plug_it_in() {
        let mut o = HidOpener {
            selector: Selector::Ids {
                vid: 0xfffe,
                pid: 0xfffd,
                serial: None,
            },
        };
        let e = o.open().unwrap_err();
        let t = e.to_string();
        assert!(e.is_absent(), "{t}");
        assert!(t.contains("HID device fffe:fffd is not connected"), "{t}");
        assert!(t.contains("lsusb"), "{t}");
    }

    #[test]
    fn a_non_hidraw_path_is_refused() {
        let mut o = HidOpener {
            selector: Selector::Path("/dev/null".into()),
        };
        let t = o.open().unwrap_err().to_string();
        assert!(t.contains("/dev/null"), "{t}");
    }

    #[test]
    fn permission_errors_suggest_a_udev_rule() {
        let sel = Selector::Ids {
            vid: 0x1209,
            pid: 0x4d41,
            serial: None,
        };
        let e = open_error(
            "HID device 1209:4d41 at /dev/hidraw3".into(),
            &HidError::HidApiError {
                message:
                    "failed to open device with path /dev/hidraw3: Permission denied (os error 13)"
                        .into(),
            },
            &hints(&sel),
        );
        let t = e.to_string();
        assert!(
            t.starts_with("no permission to open HID device 1209:4d41 at /dev/hidraw3"),
            "{t}"
        );
        assert!(t.contains("ATTRS{idVendor}==\"1209\""), "{t}");
        assert!(t.contains("plugdev"), "{t}");
    }
}
