//! Plain-words explanations of iceoryx2 failures, so every process gives the
//! user the same clear message instead of an enum name.

use iceoryx2::service::builder::event::{EventOpenError, EventOpenOrCreateError};
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeCreateError, PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};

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
        _ => {
            "the service exists with settings this process cannot use: stop every process of the bus and start again"
        }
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
        _ => {
            "the event service exists with settings this process cannot use: stop every process of the bus and start again"
        }
    }
}

/// What a failure to create a pub-sub service means.
pub fn pubsub_create(e: PublishSubscribeCreateError) -> &'static str {
    use PublishSubscribeCreateError as E;
    match e {
        E::AlreadyExists | E::IsBeingCreatedByAnotherInstance => {
            "another process created it at the same moment; is a second fusion service running on this bus?"
        }
        E::InsufficientPermissions => {
            "permission denied: all processes of a bus must run as the same user (iceoryx2 files are owner-only)"
        }
        E::ServiceInCorruptedState | E::HangsInCreation => {
            "leftovers of a process killed while creating it are in the way: stop every process of the bus and start again"
        }
        E::Interrupt => "interrupted by a signal",
        _ => "iceoryx2 could not create the shared memory (is /dev/shm full?)",
    }
}

/// What a failure to open or create a pub-sub service means.
pub fn pubsub_open_or_create(e: PublishSubscribeOpenOrCreateError) -> &'static str {
    match e {
        PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(e) => pubsub_open(e),
        PublishSubscribeOpenOrCreateError::PublishSubscribeCreateError(e) => pubsub_create(e),
        PublishSubscribeOpenOrCreateError::SystemInFlux => {
            "another process keeps creating and removing the service; retry"
        }
    }
}

/// What a failure to open or create an event service means.
pub fn event_open_or_create(e: EventOpenOrCreateError) -> &'static str {
    match e {
        EventOpenOrCreateError::EventOpenError(e) => event_open(e),
        EventOpenOrCreateError::EventCreateError(_) => {
            "iceoryx2 could not create the event service (permissions, or leftovers of a killed process: stop every process of the bus and start again)"
        }
        EventOpenOrCreateError::SystemInFlux => {
            "another process keeps creating and removing the service; retry"
        }
    }
}
