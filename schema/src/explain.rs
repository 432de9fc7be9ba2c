//! Plain-words explanations of iceoryx2 failures, so every process gives the
//! user the same clear message instead of an enum name.

use iceoryx2::service::builder::event::EventOpenError;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError;

/// What a failure to open a pub-sub service means and what to do about it.
pub fn pubsub_open(e: PublishSubscribeOpenError) -> &'static str {
    use PublishSubscribeOpenError as E;
    match e {
        E::DoesNotExist => {
            "the service does not exist yet: is the fusion service (`trackbus up`) running on this bus?"
        }
        E::IncompatibleTypes => {
            "the service was created with a different sample layout: every process on the bus must be built from the same trackbus version (layout v1)"
        }
        E::VersionMismatch => {
            "the service was created by a different iceoryx2 version: rebuild every process of the bus from one trackbus checkout"
        }
        E::InsufficientPermissions => {
            "permission denied: all processes of a bus must run as the same user (iceoryx2 files are owner-only)"
        }
        E::ExceedsMaxNumberOfNodes
        | E::DoesNotSupportRequestedAmountOfNodes
        | E::DoesNotSupportRequestedAmountOfPublishers
        | E::DoesNotSupportRequestedAmountOfSubscribers => {
            "the service is full: raise [fusion] max_readers or spare_devices in lab.toml and restart the fusion service"
        }
        E::ServiceInCorruptedState | E::HangsInCreation => {
            "the service is half-created or corrupted, probably by a process killed while creating it: stop every process of the bus and start again"
        }
        E::IsMarkedForDestruction => "the service is being removed; retry in a moment",
        E::Interrupt => "interrupted by a signal",
        _ => "the service exists with settings this process cannot use: stop every process of the bus and start again",
    }
}

/// What a failure to open an event service means and what to do about it.
pub fn event_open(e: EventOpenError) -> &'static str {
    use EventOpenError as E;
    match e {
        E::DoesNotExist => {
            "the event service does not exist yet: is the fusion service (`trackbus up`) running on this bus?"
        }
        E::InsufficientPermissions => {
            "permission denied: all processes of a bus must run as the same user (iceoryx2 files are owner-only)"
        }
        E::ExceedsMaxNumberOfNodes
        | E::DoesNotSupportRequestedAmountOfNodes
        | E::DoesNotSupportRequestedAmountOfListeners
        | E::DoesNotSupportRequestedAmountOfNotifiers => {
            "the event service is full: raise [fusion] max_readers or spare_devices in lab.toml and restart the fusion service"
        }
        E::Interrupt => "interrupted by a signal",
        _ => "the event service exists with settings this process cannot use: stop every process of the bus and start again",
    }
}
