//! A driver's report on the bus: its newest warning or error, on
//! `<bus>/v1/driver/<device>`, so `trackbus status` shows why a driver
//! cannot connect (the fusion service only sees samples, and a driver that
//! cannot connect sends none).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use iceoryx2::prelude::ipc;
use trackbus_schema::{BusName, DriverReport, Name, now_nanos};

use crate::logging::last_problem;

/// How often the report is published.
pub const REPORT_INTERVAL: Duration = Duration::from_millis(250);

/// Drivers that may publish one device's report at once (a make-before-break
/// swap runs two).
const REPORT_PUBLISHERS: usize = 4;
/// Readers of one device's report at once.
const REPORT_SUBSCRIBERS: usize = 16;

/// Publishes the report of one device from a thread of its own (with its own
/// node: iceoryx2 ports stay on the thread that made them) until dropped.
#[derive(Debug)]
pub struct DriverReporter {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl DriverReporter {
    /// Starts reporting `device` on `bus`. Failing to join the bus only
    /// loses the report: the driver goes on.
    pub fn start(bus: &BusName, device: Name) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let (bus, flag) = (bus.clone(), stop.clone());
        let thread = std::thread::Builder::new()
            .name("driver-report".into())
            .spawn(move || run(&bus, device, &flag))
            .ok();
        Self { stop, thread }
    }
}

impl Drop for DriverReporter {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn run(bus: &BusName, device: Name, stop: &AtomicBool) {
    let Ok(node) = crate::publish::join::<ipc::Service>(bus, &format!("report/{device}")) else {
        return;
    };
    let Ok(name) = bus.driver_report_service(&device) else {
        return;
    };
    let Ok(service) = node
        .service_builder(&name)
        .publish_subscribe::<DriverReport>()
        .max_publishers(REPORT_PUBLISHERS)
        .max_subscribers(REPORT_SUBSCRIBERS)
        .history_size(1)
        .subscriber_max_buffer_size(1)
        .open_or_create()
    else {
        return;
    };
    let Ok(publisher) = service.publisher_builder().create() else {
        return;
    };
    let mut report = DriverReport::new(device);
    report.pid = std::process::id();
    while !stop.load(Ordering::Relaxed) {
        if let Some(p) = last_problem() {
            report.level = p.level;
            report.t_problem_nanos = p.t_nanos;
            report.problems = p.count;
            report.set_message(&p.text);
        }
        report.t_nanos = now_nanos();
        let _ = publisher.send_copy(report);
        std::thread::sleep(REPORT_INTERVAL);
    }
}

/// Opens the report service of `device` to read it, if its driver publishes
/// one.
pub fn open_report(
    node: &iceoryx2::node::Node<ipc::Service>,
    bus: &BusName,
    device: &Name,
) -> Option<iceoryx2::port::subscriber::Subscriber<ipc::Service, DriverReport, ()>> {
    let name = bus.driver_report_service(device).ok()?;
    let service = node
        .service_builder(&name)
        .publish_subscribe::<DriverReport>()
        .open()
        .ok()?;
    service.subscriber_builder().buffer_size(1).create().ok()
}
